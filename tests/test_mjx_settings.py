"""The MJX physics settings (EnvConfig: solver, iterations, contact caps, substeps) and the
settings study's instrument (benchmarks/mjx_settings.py).

Fast: each setting reaches the compiled mjx.Model (the solver options as MJX holds them, the caps
as the contact slots mjx.make_data allocates, counted independently from the C model's geoms).
Slow: the study's MJX replay under the default settings gives every demo the verdict C MuJoCo
gives it (an independent simulator, float64), so a variant the study rejects is rejected for
its physics, not for the instrument.
"""

import sys
import time

import mujoco
import numpy as np
import pytest
from mujoco import mjx

from dexjax.sim import env as E
from dexjax.sim.cenv import CEnv
from dexjax.sim.task import EnvConfig, load_task_mjmodel
from tests.conftest import REPO

sys.path.insert(0, str(REPO / "benchmarks"))


def contact_slots(cfg: EnvConfig) -> int:
    """Contacts MJX allocates for the scene under cfg."""
    return int(mjx.make_data(E.make_mjx_model(cfg))._impl.contact.dist.shape[0])


def test_solver_settings_reach_the_mjx_model():
    cfg = EnvConfig(iterations=3, ls_iterations=5, solver="CG", substeps=4)
    m = E.make_mjx_model(cfg)
    assert (m.opt.iterations, m.opt.ls_iterations) == (3, 5)
    assert m.opt.solver == mjx.SolverType.CG
    assert float(m.opt.timestep) == pytest.approx(1 / 120, rel=1e-6)
    scene = E.make_mjx_model(EnvConfig())  # the scene's own values (assets/scene.xml)
    assert (scene.opt.iterations, scene.opt.ls_iterations) == (6, 8)
    assert scene.opt.solver == mjx.SolverType.NEWTON
    c = CEnv(cfg).model  # the C twin gets the same options
    assert (c.opt.iterations, c.opt.ls_iterations, c.opt.solver) == (3, 5, mujoco.mjtSolver.mjSOL_CG)


def test_contact_caps_reach_the_mjx_model():
    assert contact_slots(EnvConfig()) == 48  # the scene's max_contact_points
    assert contact_slots(EnvConfig(max_contact_points=20)) == 20
    # One geom pair per collision function, except against the plane (MJX never culls those):
    # every geom that may touch the table, 4 contacts per box and 2 per capsule (MJX's plane
    # functions), then one pair each of capsule-box (2 contacts), box-box (4), capsule-capsule (1).
    mm = load_task_mjmodel(EnvConfig())
    t = mm.geom("table").id
    touch = [g for g in range(mm.ngeom) if g != t and (mm.geom_contype[g] & mm.geom_conaffinity[t]
                                                      or mm.geom_contype[t] & mm.geom_conaffinity[g])]
    types = mm.geom_type[touch]
    plane = 4 * np.sum(types == mujoco.mjtGeom.mjGEOM_BOX) + 2 * np.sum(
        types == mujoco.mjtGeom.mjGEOM_CAPSULE)
    assert len(touch) == 21  # cube box and capsules, palm and wrist boxes, 15 finger capsules
    assert contact_slots(EnvConfig(max_geom_pairs=1, max_contact_points=1000)) == plane + 2 + 4 + 1


@pytest.mark.parametrize("field, value", [("solver", "PGS"), ("max_contact_points", 0),
                                          ("max_geom_pairs", 2.5), ("iterations", -1)])
def test_bad_settings_are_refused(field, value):
    with pytest.raises(ValueError, match=f"EnvConfig.{field} is"):
        EnvConfig(**{field: value})


def test_a_cap_needs_the_scene_numeric():
    bare = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1 1 1' type='box'/>"
                                          "</worldbody></mujoco>")
    with pytest.raises(ValueError, match="no custom numeric 'max_geom_pairs'"):
        E.make_mjx_model(EnvConfig(max_geom_pairs=4), bare)


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["default", "iterations=2,ls_iterations=4"])
def test_settings_keep_the_demos_verdicts(tmp_path, variant):
    """Two demos made and validated in C MuJoCo, replayed by the study in MJX (batch 4: each
    twice) under the default settings and the faster ones the study kept on 20 demos (README,
    "MJX settings"): the same lifted / placed / NaN verdicts."""
    import mjx_settings as S

    from dexjax.retarget import retarget_batch
    from dexjax.sim.demos import DemosConfig, make_demos, read_index

    make_demos(DemosConfig(num=2), tmp_path, retarget_batch, log=lambda *_: None)
    demos = S.load_demo_set(tmp_path)
    ref = S.c_verdicts(demos)
    records = read_index(tmp_path)["demos"]
    assert ref["passed"].tolist() == [r["passed"] for r in records]  # the validation's verdicts
    (row,), skipped = S.study([S.parse_variant(variant)], demos, ref, batch=4, budget_s=float("inf"),
                              min_gain=0.0, t_start=time.perf_counter())
    assert not skipped
    assert row["kept"], row["changed"]
    assert row["passed"] == int(ref["passed"].sum())
