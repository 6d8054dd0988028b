"""Numba kernels of tunnelreport.control against their numpy references (hypothesis)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from tunnelreport.control import kernels
from tunnelreport.control.mpc import LinearMPC, MPCParams
from tunnelreport.control.vehicle import VehicleParams, _pack

SEEDS = st.integers(0, 2**32 - 1)
P = VehicleParams()
MPC = LinearMPC(MPCParams(horizon_steps=6))  # small horizon: same code paths, faster


@settings(max_examples=40, deadline=None)
@given(SEEDS, st.integers(1, 8), st.floats(0.001, 0.05))
def test_vehicle_step_matches_reference(seed, n_sub, dt):
    rng = np.random.default_rng(seed)
    s = rng.normal(0, 0.3, 10)
    cmd = rng.normal(0, 0.2, 4)
    dist = rng.normal(0, 0.5, 3)
    k, tau, drag, g = _pack(P)
    got = kernels.vehicle_step_kernel(s, cmd, dt, n_sub, k, tau, drag, g, dist)
    want = kernels.vehicle_step_ref(s, cmd, dt, n_sub, k, tau, drag, g, dist)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


@settings(max_examples=20, deadline=None)
@given(SEEDS, st.integers(1, 5))
def test_integrate_trajectory_matches_reference(seed, n_out):
    rng = np.random.default_rng(seed)
    s = rng.normal(0, 0.3, 10)
    cmd = rng.normal(0, 0.2, 4)
    dist = rng.normal(0, 0.5, 3)
    k, tau, drag, g = _pack(P)
    got = kernels.integrate_trajectory_kernel(s, cmd, 0.005, n_out, 5, k, tau, drag, g, dist)
    want = kernels.integrate_trajectory_ref(s, cmd, 0.005, n_out, 5, k, tau, drag, g, dist)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(SEEDS)
def test_kf_step_matches_reference(seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=9)
    a = rng.normal(size=3)
    z = rng.normal(size=6)
    got = kernels.kf_step_kernel(x, MPC.F, MPC.G, MPC.K_kf, a, z)
    np.testing.assert_allclose(got, kernels.kf_step_ref(x, MPC.F, MPC.G, MPC.K_kf, a, z), atol=1e-12)


def _vector_args(rng, preview: bool):
    N = MPC.params.horizon_steps
    n = MPC.qp["n"]
    m = MPC.qp["A"].shape[0]
    r = rng.normal(size=(N + 1, 6)) if preview else np.tile(rng.normal(size=6), (N + 1, 1))
    return (
        (
            rng.normal(size=8),
            rng.normal(size=3),
            r,
            rng.normal(size=3),
            MPC.model.Mr,
            MPC.model.Md,
            MPC._Qd,
            MPC._P,
            MPC._Rd,
            MPC._Rdelta,
            MPC._Bd,
        ),
        n,
        m,
    )


@settings(max_examples=40, deadline=None)
@given(SEEDS, st.booleans())
def test_mpc_vectors_match_reference(seed, preview):
    rng = np.random.default_rng(seed)
    args, n, m = _vector_args(rng, preview)
    out_k = [np.zeros(n), np.zeros(m), np.zeros(m)]
    out_r = [np.zeros(n), np.zeros(m), np.zeros(m)]
    u_k = kernels.mpc_vectors_kernel(*args, *out_k)
    u_r = kernels.mpc_vectors_ref(*args, *out_r)
    np.testing.assert_allclose(u_k, u_r, atol=1e-12)
    for a, b in zip(out_k, out_r, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-10)


@settings(max_examples=40, deadline=None)
@given(SEEDS, st.booleans(), st.booleans())
def test_mpc_prepare_matches_reference(seed, use_obs, preview):
    rng = np.random.default_rng(seed)
    N = MPC.params.horizon_steps
    n, m = MPC.qp["n"], MPC.qp["A"].shape[0]
    ref_p = rng.normal(size=(N + 1, 3)) if preview else rng.normal(size=(1, 3))
    ref_v = rng.normal(size=(N + 1, 3)) if preview else np.zeros((1, 3))
    xhat = rng.normal(size=9)
    att = rng.normal(0, 0.2, 3)
    u_prev = rng.normal(size=3)
    z = rng.normal(size=6)
    roll, pitch, yaw = (float(v) for v in rng.normal(0, 0.3, 3))
    vb = np.r_[np.abs(rng.normal(size=3)), 1e30]
    outs = []
    for fn in (kernels.mpc_prepare_kernel, kernels.mpc_prepare_ref):
        st_ = [xhat.copy(), att.copy(), np.zeros(n), np.zeros(m), np.zeros(m), np.zeros(8), np.zeros(3), np.zeros(4)]
        fn(
            st_[0],
            st_[1],
            u_prev,
            MPC.F,
            MPC.G,
            MPC.K_kf,
            z,
            roll,
            pitch,
            yaw,
            use_obs,
            MPC._dmax,
            9.8066,
            4.1,
            ref_p,
            ref_v,
            MPC.model.Mr,
            MPC.model.Md,
            MPC._Qd,
            MPC._P,
            MPC._Rd,
            MPC._Rdelta,
            MPC._Bd,
            vb,
            st_[2],
            st_[3],
            st_[4],
            st_[5],
            st_[6],
            st_[7],
        )
        outs.append(st_)
    for a, b in zip(*outs, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-10)


@settings(max_examples=60, deadline=None)
@given(SEEDS, st.booleans(), st.sampled_from([0.0, 0.3, -2.0]))
def test_mpc_finish_matches_reference(seed, octagon, dpsi):
    rng = np.random.default_rng(seed)
    sol = rng.normal(0, 0.2, 12)
    x0 = rng.normal(0, 0.5, 8)
    fin = np.array([0.093, 0.143, 3.0, 1.0, 0.184, 0.756, 10.76, 7.01, 0.924, 0.184])
    dz = float(rng.normal(0, 0.5))
    outs = []
    for fn in (kernels.mpc_finish_kernel, kernels.mpc_finish_ref):
        u_prev, cmd = np.zeros(3), np.zeros(4)
        fn(sol, 5, fin, x0, dz, octagon, dpsi, 0.4, u_prev, cmd)
        outs.append((u_prev, cmd))
    for a, b in zip(outs[0], outs[1], strict=True):
        np.testing.assert_allclose(a, b, atol=1e-12)
