"""Display names shared by the evaluation's tables and figures."""

from __future__ import annotations

FAMILY_LABELS = {
    "id_test": "ID",
    "ring": "Ring OOD",
    "mutual_knn": "Mutual-kNN",
    "size_ood": "Size OOD",
    "equal_weighted": "Equal-weighted",
}
METHOD_LABELS = {"cs-jepa": "CS-JEPA", "future-recon": "Future-Recon"}
KIND_LABELS = {"z": "Z_hat(t+4) probe (1105-D)", "h": "matched h_t probe (64-D)"}


def p_text(x: float) -> str:
    """A p value: six decimals, or scientific below 1e-4."""
    return f"{x:.6f}" if x >= 1e-4 else f"{x:.2e}"


def paper_number(x: float | None, signed: bool = False) -> str:
    """A number as the paper's tables print it: five decimals, no leading zero (.01553, +.02088)."""
    if x is None:
        return "–"
    text = f"{x:+.5f}" if signed else f"{x:.5f}"
    return text.replace("0.", ".", 1) if abs(x) < 1 else text
