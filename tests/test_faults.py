"""Fault model: pure functions of (seed, episode, link, step), presets, receiver inbox semantics."""

import numpy as np
import pytest

from swarm_runtime.config import FaultConfig, RunConfig
from swarm_runtime.faults import FaultModel, gilbert_elliott_losses
from swarm_runtime.inbox import MemoryInbox


def test_decisions_are_pure_and_order_independent():
    cfg = FaultConfig.preset("combined")
    a = FaultModel(cfg, 7, 2, 200, 4)
    b = FaultModel(cfg, 7, 2, 200, 4)
    # query b in a different order: same answers
    fwd = [(a.delivered(0, 1, s), a.release(0, 1, s)) for s in range(200)]
    _ = [b.delivered(3, 2, s) for s in range(200)]
    back = [(b.delivered(0, 1, s), b.release(0, 1, s)) for s in reversed(range(200))][::-1]
    assert fwd == back
    other_episode = FaultModel(cfg, 7, 3, 200, 4)
    assert [other_episode.delivered(0, 1, s) for s in range(200)] != [x for x, _ in fwd]


def test_every_link_and_run_seed_has_its_own_schedule():
    # The stream is drawn from (seed, episode, src, dst): drop any of them and links share losses.
    cfg = FaultConfig.preset("loss")
    fm = FaultModel(cfg, 7, 2, 200, 4)
    schedule = lambda model, src, dst: [model.delivered(src, dst, s) for s in range(200)]  # noqa: E731
    assert schedule(fm, 0, 1) != schedule(fm, 0, 2)  # another receiver
    assert schedule(fm, 0, 1) != schedule(fm, 2, 1)  # another sender
    assert schedule(fm, 0, 1) != schedule(fm, 1, 0)  # the reverse direction
    assert schedule(fm, 0, 1) != schedule(FaultModel(cfg, 8, 2, 200, 4), 0, 1)  # another run seed


def test_presets_rates():
    loss = FaultModel(FaultConfig.preset("loss"), 0, 0, 2000, 4)
    rate = 1 - np.mean([loss.delivered(1, 2, s) for s in range(2000)])
    assert 0.16 < rate < 0.24
    clean = FaultModel(FaultConfig.preset("clean"), 0, 0, 50, 4)
    assert all(clean.delivered(0, 1, s) and clean.release(0, 1, s) == s + 1 for s in range(50))
    delay = FaultModel(FaultConfig.preset("delay"), 0, 0, 500, 4)
    extra = np.array([delay.release(0, 1, s) - s for s in range(500)])
    assert set(extra.tolist()) == {2, 3}
    with pytest.raises(ValueError):
        FaultConfig.preset("nope")
    with pytest.raises(ValueError):
        FaultConfig(loss_prob=1.5)
    with pytest.raises(ValueError):
        RunConfig.from_dict({"robots": 4, "bogus": 1})


def test_jitter_is_drawn_independently_of_loss():
    # Among the messages the combined preset delivers, half still get the extra step: were jitter
    # read from the loss draw, a delivered message (draw >= 0.2) would be jittered with 0.375.
    fm = FaultModel(FaultConfig.preset("combined"), 0, 0, 4000, 4)
    delivered = [s for s in range(4000) if fm.delivered(0, 1, s)]
    extra = np.array([fm.release(0, 1, s) - s for s in delivered])  # delay + jitter + the link's phase order
    assert len(set(extra.tolist())) == 2
    assert 0.46 < np.mean(extra == extra.max()) < 0.54


def test_async_phase_orders_release():
    cfg = FaultConfig(async_updates=True)
    fm = FaultModel(cfg, 1, 0, 10, 4)
    phases = [fm.phase(i) for i in range(32)]
    assert len(set(phases)) > 1
    i, j = next((i, j) for i in range(32) for j in range(32) if phases[i] < phases[j])
    assert fm.release(i, j, 5) == 5  # i fired earlier inside the same model period
    assert fm.release(j, i, 5) == 6


def test_gilbert_elliott_is_bursty():
    cfg = FaultConfig(burst=True, ge_p_good_bad=0.05, ge_p_bad_good=0.2, ge_loss_good=0.0, ge_loss_bad=1.0)
    lost = gilbert_elliott_losses(cfg, *np.random.default_rng(0).random((2, 20000)))
    rate = lost.mean()
    assert 0.15 < rate < 0.25  # stationary bad share 0.05 / 0.25 = 0.2
    p_loss_after_loss = lost[1:][lost[:-1]].mean()
    assert p_loss_after_loss > 0.6  # bursts, unlike Bernoulli(0.2)
    # the good state loses too (the default ge_loss_good is 0.02): a chain that never leaves it
    never_bad = FaultConfig(burst=True, ge_p_good_bad=0.0, ge_p_bad_good=1.0, ge_loss_good=0.1, ge_loss_bad=1.0)
    assert 0.08 < gilbert_elliott_losses(never_bad, *np.random.default_rng(0).random((2, 20000))).mean() < 0.12


@pytest.mark.parametrize("fault", [FaultConfig.preset(name) for name in ("loss", "delay", "combined")]
                         + [FaultConfig(burst=True, delay_steps=1, jitter_prob=0.5, async_updates=True)])
def test_a_shorter_episode_sees_a_prefix_of_a_longer_ones_faults(fault):
    # The draws of a step must not depend on how many steps the episode has (--steps).
    short, long = FaultModel(fault, 3, 1, 100, 4), FaultModel(fault, 3, 1, 200, 4)
    for src, dst in [(0, 1), (1, 0), (4, 2)]:
        for s in range(100):
            assert short.delivered(src, dst, s) == long.delivered(src, dst, s), (src, dst, s)
            assert short.release(src, dst, s) == long.release(src, dst, s), (src, dst, s)
    assert [short.skips(2, s) for s in range(100)] == [long.skips(2, s) for s in range(100)]
    assert short.phase(2) == long.phase(2)


def test_inbox_keeps_newest_released_and_counts():
    fm = FaultModel(FaultConfig(delay_steps=1), 0, 0, 20, 4)  # release = s + 2
    box = MemoryInbox(0, fm, 64)
    h = lambda v: np.full(64, v, dtype=np.float32)
    box.offer(1, 4, h(4), 10, current_step=5)
    box.offer(1, 3, h(3), 10, current_step=5)  # reordered arrival
    mean, used = box.neighbor_mean([1, 2], {0, 1, 2}, current_step=5)
    assert used == [1] and mean[0] == 3.0  # step 4 not released before step 6
    mean, _ = box.neighbor_mean([1], {1}, current_step=6)
    assert mean[0] == 4.0
    assert box.missing([1], {1}, 6) == []  # holds robot 1's step 4, the newest released by step 6
    assert box.missing([2], {2}, 6) == [(2, 4)]  # the model says robot 2's step 4 is due too
    assert box.missing([2], set(), 6) == []  # dead neighbours are not waited for
    zero, used = box.neighbor_mean([2], {2}, 6)
    assert used == [] and not zero.any()
    box.offer(1, 2, h(2), 10, current_step=9)
    assert box.stats[1].late == 1 and box.stats[1].delivered == 3


def test_neighbor_mean_leaves_out_dead_neighbours():
    box = MemoryInbox(0, FaultModel(FaultConfig(), 0, 0, 20, 4), 64)
    box.offer(1, 3, np.full(64, 1.0, np.float32), 0, current_step=4)
    box.offer(2, 3, np.full(64, 5.0, np.float32), 0, current_step=4)
    mean, used = box.neighbor_mean([1, 2], {1}, current_step=4)  # robot 2 died
    assert used == [1] and mean[0] == 1.0


def test_a_lost_memory_is_counted_as_dropped_only():
    box = MemoryInbox(0, FaultModel(FaultConfig(loss_prob=1.0), 0, 0, 20, 4), 64)
    box.offer(1, 3, np.ones(64, np.float32), 0, current_step=4)
    stats = box.stats[1]
    assert (stats.received, stats.delivered, stats.dropped) == (1, 0, 1) and not box.holds(1, 3)


def test_summary_names_the_fault_parameters_flags_changed():
    from dataclasses import replace

    from swarm_runtime.config import FaultConfig, RunConfig
    from swarm_runtime.stats import _fault_overrides

    preset = FaultConfig.preset("combined")
    assert _fault_overrides(RunConfig(robots=5, faults="combined", fault=preset)) == {}
    changed = RunConfig(robots=5, faults="combined", fault=replace(preset, loss_prob=0.3, burst=True))
    assert _fault_overrides(changed) == {"loss_prob": 0.3, "burst": True}


def test_a_run_config_without_fault_parameters_takes_its_named_presets():
    # Naming a preset and no parameters must mean that preset, never another one's parameters.
    from swarm_runtime.config import FAULT_PRESETS, FaultConfig, RunConfig

    for name in FAULT_PRESETS:
        cfg = RunConfig(robots=4, faults=name)
        assert cfg.fault == FaultConfig.preset(name)
        assert RunConfig.from_dict(cfg.to_dict()) == cfg
    assert RunConfig(robots=4).fault == FaultConfig.preset("combined")  # the paper's default
