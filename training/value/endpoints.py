"""Value-study endpoints of one trained run's test predictions.

Each row is one (context, receiver, plan): the true utility u(a) and its prediction u_hat(a). A
group is one context-receiver pair; its rows are that receiver's candidate plans. Per scope (all
rows, or one swarm size):

* ``mse``: mean over rows of (u_hat - u)^2, on u (the primary endpoint);
* ``pearson``: mean over groups of the within-group Pearson correlation of the predicted score
  s_hat = plan_scores(u_hat, alphas) with the true score s = plan_scores(u, alphas) over the group's
  plans (groups where either score is constant have none and are counted in ``pearson_undefined``);
* ``regret``: mean over groups of max(s) - s[argmax s_hat] (ties: the lowest plan id).
"""

from __future__ import annotations

import io
import os
import zipfile
from dataclasses import dataclass, fields
from typing import Mapping

import numpy as np

from physics_server.branches import plan_scores
from swarm_common.atomic import atomic_write
from swarm_common.one_line import one_line

SCOPES: dict[str, int | None] = {"overall": None, "n8": 8, "n16": 16, "n32": 32}
"""Scope name -> swarm size of its rows (None: every row)."""

_INT_FIELDS = ("group", "context", "n_robots", "plan")
_FLOAT_FIELDS = ("alphas", "u_true", "u_hat")


@dataclass(frozen=True)
class ValueRows:
    """Test predictions of one trained run: M rows, each one (context, receiver, plan).

    group [M] int (one id per context-receiver pair), context [M] int, n_robots [M] int, plan [M]
    int, alphas [M, S] float (the row's plan), u_true [M] float, u_hat [M] float.
    """

    group: np.ndarray
    context: np.ndarray
    n_robots: np.ndarray
    plan: np.ndarray
    alphas: np.ndarray
    u_true: np.ndarray
    u_hat: np.ndarray

    def __post_init__(self) -> None:
        for name in _INT_FIELDS:
            value = np.asarray(getattr(self, name))
            if value.ndim != 1 or not np.issubdtype(value.dtype, np.integer):
                raise ValueError(f"ValueRows.{name} must be a 1-D int array, got dtype {value.dtype} shape {value.shape}")
            object.__setattr__(self, name, value.astype(np.int64))
        for name in _FLOAT_FIELDS:
            value = np.asarray(getattr(self, name))
            if not (np.issubdtype(value.dtype, np.floating) or np.issubdtype(value.dtype, np.integer)):
                raise ValueError(f"ValueRows.{name} must be a float array, got dtype {value.dtype}")
            value = value.astype(np.float64)
            if not np.all(np.isfinite(value)):
                raise ValueError(f"ValueRows.{name} has non-finite values")
            object.__setattr__(self, name, value)
        m = self.group.shape[0]
        if m == 0:
            raise ValueError("ValueRows needs at least one row")
        for name in _INT_FIELDS + ("u_true", "u_hat"):
            if getattr(self, name).shape != (m,):
                raise ValueError(f"ValueRows.{name} has shape {getattr(self, name).shape}, expected ({m},)")
        if self.alphas.ndim != 2 or self.alphas.shape[0] != m or self.alphas.shape[1] < 1:
            raise ValueError(f"ValueRows.alphas has shape {self.alphas.shape}, expected ({m}, S)")
        self._check_groups()

    def _check_groups(self) -> None:
        """A group is one context-receiver pair: one context, one swarm size, each plan once."""
        order = np.lexsort((self.plan, self.group))  # [M] by group, then plan
        group, plan = self.group[order], self.plan[order]
        same = group[1:] == group[:-1]  # [M-1] neighbours in one group
        for name in ("context", "n_robots"):
            value = getattr(self, name)[order]
            if np.any(same & (value[1:] != value[:-1])):
                raise ValueError(f"ValueRows: a group spans more than one {name}")
        if np.any(same & (plan[1:] == plan[:-1])):
            raise ValueError("ValueRows: a group holds the same plan twice")

    def save(self, path: str | os.PathLike) -> None:
        """Write the rows as an uncompressed .npz, atomically."""
        arrays = {f.name: getattr(self, f.name) for f in fields(self)}
        atomic_write(path, lambda handle: np.savez(handle, **arrays))

    @classmethod
    def load(cls, path: str | os.PathLike) -> "ValueRows":
        """Read rows written by ``save``; a missing, unreadable or malformed file is a one-line
        ValueError naming it."""
        expected = {f.name for f in fields(cls)}
        try:
            data = np.load(path, allow_pickle=False)
            if not isinstance(data, np.lib.npyio.NpzFile):
                raise ValueError("not an .npz archive")
            with data:
                keys = set(data.files)
                if keys != expected:
                    raise ValueError(f"keys {sorted(keys)}, expected {sorted(expected)}")
                arrays = {name: data[name] for name in expected}
            return cls(**arrays)
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, io.UnsupportedOperation) as exc:
            raise ValueError(one_line(f"{os.fspath(path)}: not a ValueRows file: {one_line(exc)}")) from None


def _group_endpoints(s_true: np.ndarray, s_hat: np.ndarray) -> tuple[float | None, float]:
    """Pearson r (None where either score is constant) and regret of one group's plans [P]."""
    regret = float(s_true.max() - s_true[int(np.argmax(s_hat))])  # argmax: first of ties
    if np.ptp(s_true) == 0.0 or np.ptp(s_hat) == 0.0:
        return None, regret
    return float(np.corrcoef(s_true, s_hat)[0, 1]), regret


def scope_endpoints(rows: ValueRows, mask: np.ndarray) -> dict:
    """Endpoints of the rows selected by ``mask [M] bool`` (at least one row)."""
    order = np.flatnonzero(mask)
    order = order[np.lexsort((rows.plan[order], rows.group[order]))]  # [m] by group, then plan
    u_true, u_hat = rows.u_true[order], rows.u_hat[order]  # [m]
    s_true = plan_scores(u_true, rows.alphas[order])  # [m]
    s_hat = plan_scores(u_hat, rows.alphas[order])  # [m]
    starts = np.flatnonzero(np.r_[True, rows.group[order][1:] != rows.group[order][:-1]])  # [G]
    pearsons, regrets = [], []
    for t, h in zip(np.split(s_true, starts[1:]), np.split(s_hat, starts[1:])):
        r, regret = _group_endpoints(t, h)
        regrets.append(regret)
        if r is not None:
            pearsons.append(r)
    return {
        "mse": float(np.mean((u_hat - u_true) ** 2)),
        "pearson": float(np.mean(pearsons)) if pearsons else None,
        "regret": float(np.mean(regrets)),
        "rows": int(order.size),
        "groups": int(starts.size),
        "pearson_undefined": int(starts.size - len(pearsons)),
    }


def value_endpoints(rows: ValueRows, scopes: Mapping[str, int | None] = SCOPES) -> dict[str, dict]:
    """Endpoints per scope (name -> swarm size, None for every row); a scope with no rows is left out."""
    out = {}
    for name, n_robots in scopes.items():
        if n_robots is not None and (not isinstance(n_robots, (int, np.integer)) or isinstance(n_robots, bool)):
            raise ValueError(f"scope {name!r}: swarm size must be an int or None, got {n_robots!r}")
        mask = np.ones(rows.group.shape, bool) if n_robots is None else rows.n_robots == n_robots  # [M]
        if mask.any():
            out[name] = scope_endpoints(rows, mask)
    return out


__all__ = ["SCOPES", "ValueRows", "scope_endpoints", "value_endpoints"]
