"""Small in-memory records the pipeline and resize tests share: :data:`K0` and
:func:`small_record`."""

from __future__ import annotations

import numpy as np

K0 = np.array([[200.0, 0.0, 79.5], [0.0, 210.0, 59.5], [0.0, 0.0, 1.0]])


def small_record(i: int, n: int = 2, hw: tuple[int, int] = (120, 160)) -> dict:
    """A small record with n objects whose boxes are the projections of their centres ± 5 px."""
    rng = np.random.default_rng(i)
    t = np.stack(
        [rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n), rng.uniform(0.8, 1.2, n)], 1
    )
    uv = (t @ K0.T)[:, :2] / t[:, 2:]
    return dict(
        id=f"rec{i:03d}",
        image=rng.integers(0, 256, (*hw, 3), dtype=np.uint8),
        depth=rng.uniform(0.5, 2.0, hw).astype(np.float32),
        K=K0.copy(),
        labels=np.arange(n) % 3,
        R=np.tile(np.eye(3), (n, 1, 1)),
        t=t,
        boxes=np.concatenate([uv - 5, uv + 5], 1),
        masks=np.zeros((n, *hw), bool),
        visib_fract=np.linspace(0.9, 0.3, n),
    )
