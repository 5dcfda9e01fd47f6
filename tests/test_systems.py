"""The system models against independent derivations (paper eq. 19, a Lagrangian)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp

from reachaudit.systems import SystemFileError, load_system

RNG = np.random.default_rng(12345)


def test_quadrotor_matches_paper_eq19() -> None:
    q = load_system("quadrotor")
    kT, g, kp = 5.5556e-5, -9.8, 1 / 0.15
    for _ in range(50):
        x = RNG.uniform([0.0, -6.0, 260.0], [3.2, 6.0, 600.0])
        u = RNG.uniform(280.0, 580.0, 1)
        d = RNG.normal(size=2)
        expected = np.array([x[1], kT * x[2] ** 2 + g + d[0], kp * (u[0] - x[2]) + d[1]])
        np.testing.assert_allclose(q.f(x, u, d), expected, rtol=1e-12, atol=1e-12)


def test_quadrotor_constraint_is_signed_distance_to_the_room() -> None:
    q = load_system("quadrotor")
    for z, want in [(1.0, 0.5), (0.5, 0.0), (0.3, -0.2), (2.7, 0.1), (3.0, -0.2)]:
        assert q.l(np.array([z, 0.0, 400.0])) == pytest.approx(want)
    q2 = load_system("quadrotor:experiment2")
    assert q2.l(np.array([0.3, 0.0, 400.0])) == pytest.approx(0.1)
    np.testing.assert_allclose([q2.d_prior_lo[0], q2.d_prior_hi[0]], [-0.2, 0.2])
    np.testing.assert_allclose([q.d_prior_lo[0], q.d_prior_hi[0]], [-2.0, 2.0])


def _cartpole_lagrangian() -> sp.Lambda:
    """Equations of motion of a point-mass pole on a cart from the Lagrangian.

    Generalised force F on the cart (the cart feels u - d) and a generalised torque tau on
    the pole's angle; theta is clockwise with the pole up at 0, so the bob is at
    (p + l sin theta, l cos theta).
    """
    t = sp.symbols("t")
    M, m, ell, grav, F, tau = sp.symbols("M m l grav F tau", real=True)
    p, th = sp.Function("p")(t), sp.Function("theta")(t)
    bx, by = p + ell * sp.sin(th), ell * sp.cos(th)
    T = M * p.diff(t) ** 2 / 2 + m * (bx.diff(t) ** 2 + by.diff(t) ** 2) / 2
    L = T - m * grav * by
    eqs = [sp.diff(L.diff(q.diff(t)), t) - L.diff(q) - Q for q, Q in ((p, F), (th, tau))]
    pdd, thdd = sp.symbols("pdd thdd")
    P, PD, TH, THD = sp.symbols("P PD TH THD")
    subs = {
        p.diff(t, 2): pdd,
        th.diff(t, 2): thdd,
        p.diff(t): PD,
        th.diff(t): THD,
    }
    eqs = [e.subs(subs).subs({p: P, th: TH}) for e in eqs]
    sol = sp.solve(eqs, [pdd, thdd], dict=True)[0]
    return sp.lambdify((P, PD, TH, THD, F, tau, M, m, ell, grav), (sol[pdd], sol[thdd]), "math")


def test_cartpole_matches_lagrangian_mechanics() -> None:
    c = load_system("cartpole")
    eom = _cartpole_lagrangian()
    M, m, ell = 1.0, 0.1, 0.5
    for _ in range(50):
        x = RNG.uniform([-0.6, -5, -math.pi, -10], [0.6, 5, math.pi, 10])
        u = RNG.uniform(-25, 25, 1)
        d = np.array([RNG.uniform(-5, 5), 0.0])
        pdd, thdd = eom(*x, u[0] - d[0], 0.0, M, m, ell, 9.81)
        np.testing.assert_allclose(c.f(x, u, d), [x[1], pdd, x[3], thdd], rtol=1e-10, atol=1e-10)


def test_cartpole_pivot_channel_is_angular_acceleration() -> None:
    c = load_system("cartpole")
    x = np.array([0.1, 0.2, 0.3, 0.4])
    delta = c.f(x, np.zeros(1), np.array([0.0, 2.5])) - c.f(x, np.zeros(1), np.zeros(2))
    np.testing.assert_allclose(delta, [0, 0, 0, 2.5], atol=1e-12)


def test_cartpole_is_periodic_in_theta_and_bounds_match_spec() -> None:
    c = load_system("cartpole")
    assert c.periodic.tolist() == [False, False, True, False]
    np.testing.assert_allclose([c.u_min[0], c.u_max[0]], [-25, 25])
    np.testing.assert_allclose([c.d_prior_lo[0], c.d_prior_hi[0]], [-5, 5])
    assert c.l(np.array([0.4, 0, 0, 0])) == pytest.approx(0.1)


def test_batch_dynamics_agree_with_pointwise() -> None:
    for name in ("quadrotor", "cartpole"):
        s = load_system(name)
        X = RNG.uniform(s.grid_min, s.grid_max, (200, s.nx))
        H, G, GD = s.dynamics_batch(X)
        for i in range(0, 200, 37):
            np.testing.assert_allclose(H[i], s.h(X[i]))
            np.testing.assert_allclose(G[i], s.g(X[i]))
            np.testing.assert_allclose(GD[i], s.gd(X[i]))
        np.testing.assert_allclose(s.l_batch(X), [s.l(x) for x in X])


USER_SYSTEM = """
name = "damped_pendulum"
[constants]
grav = 9.81
ell = 2.0
b = "0.5/ell"
theta_max = 1.0
[[states]]
name = "th"
periodic = true
[[states]]
name = "om"
[[controls]]
name = "tq"
min = -1.0
max = 2.0
[[channels]]
name = "torque"
prior = [-0.1, 0.3]
[dynamics]
definitions = { s = "sin(th)" }
h = ["om", "-grav/ell*s - b*om"]
g = [["0"], ["1"]]
gd = [["0"], ["1"]]
[constraint]
l = "theta_max - abs(th)"
[grid]
min = [-3.14159, -5.0]
max = [3.14159, 5.0]
shape = [31, 31]
[effects.stiction]
channel = "torque"
expr = "-k*tanh(om/0.1)"
params = { k = { default = 0.2, min = 0.0, max = 1.0 } }
"""


def test_user_system_file_is_data_not_code(tmp_path) -> None:
    path = tmp_path / "pendulum.toml"
    path.write_text(USER_SYSTEM)
    s = load_system(str(path))
    x, u, d = np.array([0.3, -0.7]), np.array([0.5]), np.array([0.05])
    want = [-0.7, -9.81 / 2.0 * math.sin(0.3) - 0.25 * -0.7 + 0.5 + 0.05]
    np.testing.assert_allclose(s.f(x, u, d), want, rtol=1e-12)
    assert s.l(x) == pytest.approx(0.7)
    eff = s.effect("stiction")
    value = eff.value(x, u, u, np.zeros(0), eff.defaults())
    assert value == pytest.approx(-0.2 * math.tanh(-7.0))
    assert s.periodic.tolist() == [True, False]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (('h = ["om", "-grav/ell*s - b*om"]', 'h = ["om", "__import__(\'os\')"]'), "not allowed"),
        (('h = ["om", "-grav/ell*s - b*om"]', 'h = ["om", "x.real"]'), "not an allowed"),
        (('h = ["om", "-grav/ell*s - b*om"]', 'h = ["om", "mass*om"]'), "unknown name 'mass'"),
        (('h = ["om", "-grav/ell*s - b*om"]', 'h = ["om"]'), "dynamics.h must list 2"),
        (('gd = [["0"], ["1"]]', 'gd = [["0"]]'), "dynamics.gd must be a 2 x 1"),
        (("prior = [-0.1, 0.3]", "prior = [0.3, -0.1]"), "min > max"),
        (('channel = "torque"', 'channel = "force"'), "unknown channel"),
        (('b = "0.5/ell"', 'b = "0.5/zero"'), "constants.b"),
    ],
)
def test_bad_system_file_names_file_key_and_problem(tmp_path, change, message) -> None:
    path = tmp_path / "bad.toml"
    old, new = change
    assert old in USER_SYSTEM
    path.write_text(USER_SYSTEM.replace(old, new))
    with pytest.raises(SystemFileError, match=message) as info:
        load_system(str(path))
    assert str(path) in str(info.value)


def test_unknown_system_and_variant_are_clear_errors(tmp_path) -> None:
    with pytest.raises(SystemFileError, match="neither a built-in"):
        load_system("hexacopter")
    with pytest.raises(SystemFileError, match="no variant 'experiment9'"):
        load_system("quadrotor:experiment9")


def test_a_system_pickles_as_its_text_and_keeps_changed_simulator_settings() -> None:
    """Workers receive systems by pickle: the same model back (one compile per process),
    with any simulator settings a study changed."""
    import pickle

    from reachaudit.replay.simulator import with_simulator_settings

    base = load_system("quadrotor:experiment2")
    assert pickle.loads(pickle.dumps(base)) is base
    changed = with_simulator_settings(base, {"latency": {"pose": 0.007}})
    back = pickle.loads(pickle.dumps(changed))
    assert back.simulator["latency"]["pose"] == 0.007 and back.digest == base.digest
    assert back.variant == "experiment2"
