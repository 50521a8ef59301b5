"""The ideal fidelities' sensor noise: drawn in blocks, the stream of scalar draws to the bit."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.plant import Plant, _NormalStream
from guidectl.rig import load_profile


@pytest.mark.parametrize(("mu", "sigma"), [(0.0, 2.5e-6), (1e-3, 1e-5), (-3.0, 0.7)])
def test_block_draws_equal_successive_scalar_rng_normal_calls(mu: float, sigma: float) -> None:
    scalar = np.random.default_rng(11)
    stream = _NormalStream(np.random.default_rng(11))
    n = 3 * _NormalStream.BLOCK + 17  # across block boundaries
    want = [float(scalar.normal(mu, sigma)) for _ in range(n)]
    got = [stream(mu, sigma) for _ in range(n)]
    assert got == want  # bit for bit, not approximately


def test_a_seeded_ideal_plant_reads_the_same_noise_after_a_reset() -> None:
    plant = Plant(load_profile(), fidelity="second", seed=5)
    first = [plant.outputs().sensors[0].position for _ in range(50)]
    plant.reset()
    again = [plant.outputs().sensors[0].position for _ in range(50)]
    assert first == again and len(set(first)) == 50  # noisy, and reproducible
