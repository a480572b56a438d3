"""The shipped reference gaits meet the gait requirements, re-checked on their exact orbits.

The figures are recomputed here from the saved controller and fixed point (a fresh
Poincaré map and a dense re-integration) and compared with gait.json; the optimizer's
status and mesh history are read from it.
"""

import numpy as np
import pytest

from hybridstab.gait import orbit_figures
from hybridstab.gait.files import reference_gait, reference_models
from hybridstab.gait.orbit import ExactOrbit
from hybridstab.hybrid import PeriodicOrbit, numeric, poincare_map

MODELS = ["rabbit", "humanoid3d", "five_link_3d"]


def test_all_robots_ship_a_reference_gait():
    assert reference_models() == sorted(MODELS)


@pytest.fixture(scope="module", params=MODELS)
def recomputed(request):
    gait = reference_gait(request.param)
    system = gait.controller.system
    x_star = gait.x_star
    mv = poincare_map(system, x_star)
    orbit = PeriodicOrbit(x_star, numeric(system).Delta(x_star), mv.T, 0.0, 0)
    exact = ExactOrbit(gait.controller, orbit, gait.arrays["orbit_t"], gait.arrays["orbit_x"], None)
    return gait, np.linalg.norm(mv.P - x_star), orbit_figures(gait.robot, exact)


def test_reference_gait_is_an_exact_periodic_orbit(recomputed):
    gait, residual, fig = recomputed
    assert gait.meta["fixed_point_residual"] <= 1e-10
    assert residual <= 1e-9  # a fresh map, to integration accuracy
    assert fig["period"] == pytest.approx(gait.meta["period"], rel=1e-9)


def test_reference_gait_meets_the_gait_requirements(recomputed):
    gait, _, fig = recomputed
    mu = gait.meta["spec"]["mu"]
    assert fig["speed"] == pytest.approx(0.6, rel=0.01)
    assert fig["energy_balance_error"] <= 0.01
    assert 0 < fig["min_normal_force_per_weight"] <= fig["peak_normal_force_per_weight"] <= 2
    assert fig["max_friction_ratio"] < mu and fig["impact_friction_ratio"] < mu
    assert fig["impact_normal_impulse"] > 0 and fig["liftoff_velocity"] >= 0
    assert fig["min_theta_rate"] > 0  # θ strictly increasing
    for key in ("speed", "cmt", "peak_torque", "max_friction_ratio"):
        assert fig[key] == pytest.approx(gait.meta[key], rel=1e-6), key
    mesh = gait.meta["optimizer"]["mesh"]
    assert gait.meta["optimizer"]["status"] == "Solve_Succeeded"
    if len(mesh) > 1:  # refined until the CMT estimate settled
        assert abs(mesh[-1]["cmt_estimate"] / mesh[-2]["cmt_estimate"] - 1) < 0.01
    if gait.meta["model"] == "humanoid3d":  # the seed's CMT target (§VI-A)
        assert fig["cmt"] <= 0.07
        assert fig["cmt"] == pytest.approx(gait.meta["optimizer"]["estimates"]["cmt"], rel=0.03)
