"""Blahut-Arimoto, the pendulum, and the proxy-vs-empowerment landscape of paper Figure 2."""

from __future__ import annotations

import math

import numpy as np
import pytest

from study_server.pendulum.blahut_arimoto import blahut_arimoto
from study_server.pendulum.dynamics import (
    SEPARATRIX_ENERGY,
    all_sequences,
    energy,
    rollout,
    wrap,
)
from study_server.pendulum.landscape import PendulumConfig, check


@pytest.mark.parametrize("k", [1, 2, 3, 5, 8])
def test_noiseless_channel_with_k_distinct_outputs_has_log2_k_bits(k):
    # 8 inputs, each mapped deterministically to one of k outputs (every output used).
    outputs = np.arange(8) % k
    channel = np.eye(k + 2)[outputs]  # two outputs nobody reaches
    assert blahut_arimoto(channel).bits == pytest.approx(math.log2(k), abs=1e-4)


def test_channel_whose_output_ignores_the_input_has_zero_capacity():
    row = np.random.default_rng(0).dirichlet(np.ones(6))
    assert blahut_arimoto(np.tile(row, (9, 1))).bits == pytest.approx(0.0, abs=1e-9)


def test_binary_symmetric_channel_capacity_is_one_minus_its_entropy():
    e = 0.11
    h = -(e * math.log2(e) + (1 - e) * math.log2(1 - e))
    assert blahut_arimoto(np.array([[1 - e, e], [e, 1 - e]])).bits == pytest.approx(1 - h)
    # A Z channel: input 1 arrives flipped half the time; capacity log2(1 + 2^-2) = 0.3219 bits.
    z = np.array([[1.0, 0.0], [0.5, 0.5]])
    assert blahut_arimoto(z, tol=1e-7).bits == pytest.approx(math.log2(1.25), abs=1e-6)


def test_capacity_never_exceeds_log2_of_the_number_of_inputs():
    rng = np.random.default_rng(1)
    for n_x, n_y in [(3, 50), (9, 9), (27, 200)]:
        channels = rng.dirichlet(np.full(n_y, 0.05), size=(16, n_x))  # batch of 16
        cap = blahut_arimoto(channels, tol=1e-3)
        assert cap.bits.shape == (16,)
        assert (cap.bits <= math.log2(n_x) + 1e-9).all()
        assert (cap.bits <= cap.upper_bits + 1e-12).all()
        assert (cap.upper_bits - cap.bits < 1e-3).all()
        assert np.allclose(cap.p_x.sum(-1), 1.0)


def test_blahut_arimoto_rejects_rows_that_are_not_distributions():
    with pytest.raises(ValueError):
        blahut_arimoto(np.array([[0.5, 0.4], [0.5, 0.5]]))


def test_free_pendulum_conserves_energy_and_the_upright_is_an_equilibrium():
    theta0 = np.array([0.3, 2.0, -1.0, np.pi])
    omega0 = np.array([0.0, -1.0, 7.0, 0.0])
    theta, omega = rollout(theta0, omega0, np.zeros((1, 5)), hold=2.0)
    assert np.allclose(energy(theta[:, 0], omega[:, 0]), energy(theta0, omega0), atol=1e-4)
    assert abs(wrap(theta[3, 0])) == pytest.approx(np.pi) and omega[3, 0] == pytest.approx(0.0)
    # Damping takes energy out; a torque along the motion puts it in.
    th_d, om_d = rollout(theta0[:1], omega0[:1], np.zeros((1, 2)), hold=1.0, damping=0.5)
    assert energy(th_d, om_d)[0, 0] < energy(theta0[:1], omega0[:1])[0]
    assert energy(theta0[3], 0.0) == pytest.approx(SEPARATRIX_ENERGY)


def test_all_sequences_enumerates_every_torque_sequence():
    seqs = all_sequences(np.array([-1.0, 0.0, 1.0]), 3)
    assert seqs.shape == (27, 3) and len({tuple(s) for s in seqs}) == 27


def test_coarse_landscape_peaks_at_the_upright_and_is_low_below_the_separatrix(tmp_path):
    cfg = PendulumConfig(
        n_theta=13,
        n_omega=13,
        n_actions=3,
        proxy_sequences=60,
        out_png=tmp_path / "p.png",
        out_md=tmp_path / "p.md",
    )
    land = cfg.landscapes()
    emp, proxy = land["empowerment"], land["proxy"]
    assert (emp <= math.log2(3**3) + 1e-9).all() and (emp >= -1e-9).all()
    up, down = (0, 6), (6, 6)  # theta = -pi and 0, omega = 0
    assert emp[up] > emp[down] + 1.0 and proxy[up] > 10 * proxy[down]
    below = land["energy"] < SEPARATRIX_ENERGY
    for value in (emp, proxy):
        assert value[below].mean() < value[~below].mean()
        assert check(land["theta"], land["omega"], value, land["energy"]).passed
    # Symmetry of the pendulum and of the torque set: E(theta, omega) = E(-theta, -omega).
    assert np.allclose(emp, emp[::-1, ::-1], atol=0.05)
    cfg.run()
    md = (tmp_path / "p.md").read_text()
    assert "study-server pendulum --seed 0" in md and "PASS" in md
    assert (tmp_path / "p.png").stat().st_size > 10_000


def test_check_fails_a_landscape_that_peaks_at_the_bottom():
    cfg = PendulumConfig(n_theta=13, n_omega=13)
    th, om = cfg.grid()
    TH, OM = np.meshgrid(th, om, indexing="ij")
    e = energy(TH, OM)
    assert not check(th, om, -e, e).passed
