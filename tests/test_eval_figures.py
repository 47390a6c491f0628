"""The evaluation figures read alone: every one is drawn from a tiny results dict and inspected as a
matplotlib Figure (Agg): titles, axis labels, legend entries, the smoke mark, and that no text is
cut by the canvas edge or lies on another text."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from matplotlib.text import Text

from training.eval.cohort import ScoredRun, summarise_runs
from training.eval.constant_probe import constant_probe_summary
from training.eval.figures import FIGURES, eval_preset, is_smoke, main
from training.eval.pipeline import EvalConfig, RunScores, preset

FAMILIES = ("id_test", "ring", "mutual_knn", "size_ood")
TASKS = ["flocking", "formation", "coverage"] * 2


def _scores(cfg: EvalConfig, level: float, seed: int) -> RunScores:
    """Synthetic scores [E=6, F=2, K, Dr, Q=10] at error ``level``, falling with the budget."""
    rng = np.random.default_rng(seed)
    k, dr = len(cfg.budgets), cfg.n_draws
    fall = np.linspace(1.0, 0.5, k)[None, None, :, None, None]
    acc = {f: level * fall * (1 + 0.3 * rng.random((6, 2, k, dr, 10))) for f in FAMILIES}
    agr = {f: 0.5 * level * fall * (1 + 0.3 * rng.random((6, 2, k, dr, 10))) for f in FAMILIES}
    return RunScores(tasks={f: list(TASKS) for f in FAMILIES}, acc=acc, agr=agr)


def _results(cfg: EvalConfig, n_seeds: int, **extra) -> dict:
    runs = []
    for s in range(n_seeds):
        runs.append(ScoredRun(f"future-recon-seed{s}", "future-recon", s, _scores(cfg, 1.0, 100 + s)))
        runs.append(ScoredRun(f"cs-jepa-seed{s}", "cs-jepa", s, _scores(cfg, 0.95, 200 + s)))  # close means
    floor = _scores(cfg, 0.9, 7)
    floor.agr = {f: np.zeros_like(v) for f, v in floor.agr.items()}  # a constant agrees with itself
    weights = None if cfg.quantity_scaling == "fixed" else {"acc": np.full(10, 2.0), "agr": np.full(10, 3.0)}
    return {"config": cfg.to_dict(), "protocol_deviations": cfg.protocol_deviations(),
            "dataset_manifest_sha256": "0" * 64, **summarise_runs(runs, cfg, quantity_weights=weights),
            "constant_probe": {"acc": constant_probe_summary(floor, cfg, None, weights)}, **extra}


CASES = {
    "paper, 5 seeds": lambda: _results(EvalConfig(n_bootstrap=200), 5, eval_preset="paper"),
    "smoke, 2 seeds": lambda: _results(preset("smoke"), 2, eval_preset="smoke"),
    "sensitivity, 1 seed, 2 families": lambda: _results(EvalConfig(
        n_bootstrap=200, families=FAMILIES[:2], ridge_alpha_grid=(0.001, 0.1, 10.0, 1e3, 1e5, 1e7),
        quantity_scaling="label_variance"), 1),
    "30 seeds": lambda: _results(EvalConfig(n_bootstrap=200), 30),
}


def _drawn_texts(fig, monkeypatch) -> list[Text]:
    """Every non-empty text a draw of the figure renders (ticks beyond the view are not drawn)."""
    drawn, draw = [], Text.draw

    def recording(text, renderer):
        if text.get_visible() and text.get_text().strip():
            drawn.append(text)
        return draw(text, renderer)

    with monkeypatch.context() as patch:
        patch.setattr(Text, "draw", recording)
        fig.canvas.draw()
    return drawn


def _check_layout(fig, monkeypatch) -> None:
    """Every drawn text inside the canvas, and no two on each other (the watermark aside)."""
    texts = _drawn_texts(fig, monkeypatch)
    renderer = fig.canvas.get_renderer()
    canvas = fig.bbox
    boxes = []
    for text in texts:
        box = text.get_window_extent(renderer)
        assert (box.x0 >= canvas.x0 - 1 and box.y0 >= canvas.y0 - 1 and box.x1 <= canvas.x1 + 1
                and box.y1 <= canvas.y1 + 1), f"text {text.get_text()!r} is cut by the canvas edge: {box}"
        if text.get_text() != "SMOKE":
            boxes.append((text.get_text(), box.padded(-1)))
    for (a, box_a), (b, box_b) in itertools.combinations(boxes, 2):
        assert not box_a.overlaps(box_b), f"texts {a!r} and {b!r} overlap"


def _legend_texts(fig) -> list[str]:
    return [t.get_text().replace("\n", " ") for legend in fig.legends for t in legend.get_texts()]


@pytest.mark.parametrize("case", CASES)
def test_every_figure_has_its_titles_labels_and_legend_and_nothing_is_cut_or_overlaps(case, monkeypatch):
    results = CASES[case]()
    for name, draw in FIGURES.items():
        fig = draw(results, "z")
        title = fig.get_suptitle()
        assert "probe" in title, name
        assert ("SMOKE" in title) == (case.startswith("smoke")), name
        if results["protocol_deviations"]:
            assert "Not the paper's protocol" in title
        axes = fig.axes
        assert axes and all(ax.get_xlabel() for ax in axes), name
        assert axes[0].get_ylabel(), name
        assert all(ax.get_title() for ax in axes), name
        legend = _legend_texts(fig)
        assert len(legend) >= 3 and all(legend), name
        _check_layout(fig, monkeypatch)


def test_the_figures_say_what_their_marks_and_signs_are():
    results = CASES["paper, 5 seeds"]()
    curve = FIGURES["learning_curve.png"](results, "z")
    assert _legend_texts(curve)[:2] == ["CS-JEPA", "Future-Recon"]
    assert any("Constant probe" in t for t in _legend_texts(curve))
    assert "95 % bootstrap CI over 5 seeds" in curve.legends[0].get_title().get_text()
    assert "lower is better" in curve.axes[0].get_ylabel()
    assert "Ring OOD" in curve.axes[0].get_title() and "'train'" in curve.axes[0].get_xlabel()
    reduction = FIGURES["auc_reduction.png"](results, "z")
    assert "> 0: CS-JEPA has the lower error" in reduction.get_suptitle()
    assert [ax.get_ylabel() for ax in reduction.axes] == ["Error-AUC reduction vs. Future-Recon (%)"] * 2
    assert any("bootstrap CI" in t for t in _legend_texts(reduction))
    # The whiskers are the paired delta's interval relative to Future-Recon's mean AUC.
    effect = results["effects"]["z"]["acc"]["id_test"]["auc"]
    ref = np.mean([results["per_run"][f"future-recon-seed{s}"]["z"]["acc"]["id_test"]["auc"] for s in range(5)])
    whisker = reduction.axes[0].collections[0].get_segments()[0]  # the first bar's error line
    assert sorted(whisker[:, 1]) == pytest.approx([100 * effect["ci_low"] / ref, 100 * effect["ci_high"] / ref])
    seeds = FIGURES["seed_effects.png"](results, "z")
    assert [t.get_text() for t in seeds.axes[0].get_yticklabels()] == ["mean", *(f"seed {s}" for s in range(5))]
    assert all("> 0 favours CS-JEPA" in ax.get_xlabel() for ax in seeds.axes)
    assert {"One outer seed: paired Δ of its two runs", "Δ = 0: no difference"} <= set(_legend_texts(seeds))
    assert "seeds favour CS-JEPA" in seeds.axes[0].get_title()


def test_smoke_is_read_from_the_results_or_recognised_by_its_config():
    assert is_smoke(CASES["smoke, 2 seeds"]()) and not is_smoke(CASES["paper, 5 seeds"]())
    legacy = CASES["smoke, 2 seeds"]()
    del legacy["eval_preset"]  # written before the field existed
    assert eval_preset(legacy) == "smoke"
    assert eval_preset({"config": EvalConfig().to_dict()}) is None


def test_the_entry_point_rerenders_a_folders_figures_from_its_results(tmp_path, capsys):
    (tmp_path / "results.json").write_text(json.dumps(CASES["smoke, 2 seeds"]()))
    assert main([str(tmp_path)]) == 0
    for name in FIGURES:
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert capsys.readouterr().out.splitlines() == [f"wrote {tmp_path / name}" for name in FIGURES]
    assert main([str(tmp_path / "nowhere")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_swarm_eval_passes_its_preset_on_to_results_json(monkeypatch):
    from training import cli_eval

    class Stop(Exception):
        pass

    seen = []

    def evaluate(request):
        seen.append(request.preset)
        raise Stop  # the request is all this test needs

    monkeypatch.setattr(cli_eval, "evaluate_runs", evaluate)
    for name in ("smoke", "paper"):
        with pytest.raises(Stop):
            cli_eval.run(["--data", "d", "--runs", "r", "--out", "o", "--preset", name, "--no-progress"])
    assert seen == ["smoke", "paper"]
