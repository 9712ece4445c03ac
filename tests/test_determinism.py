"""A demo is a pure function of its seed and settings: not of the process, the thread or the stack
it runs on, nor of the demos its worker made before (workers/job.py promises the same bytes for
any worker count; tests/test_generate.py checks whole jobs)."""

import threading

import numpy as np

from factory.contact import ContactModel, solvers
from factory.planning.plan_contact import plan_contact
from factory.sim.demo import make_demo
from factory.sim.mujoco_model import build_mujoco_world
from factory.sim.rollout import RolloutConfig


def test_the_contact_solver_runs_the_portable_proxsuite_build():
    # ProxSuite's AVX2 / AVX-512 builds give stack-dependent last bits (factory/contact/solvers.py).
    assert solvers.proxsuite._submodule.__name__ == solvers.PORTABLE_PROXSUITE


def _contact_bits(cm, task) -> list[bytes]:
    """Exact steps (ProxSuite's contact QP) and PlanContact steps (its dense QP) of squeezes
    around the one in conftest.py, as raw bytes."""
    rng = np.random.default_rng(0)
    out = []
    for _ in range(12):
        q = np.zeros(cm.nq)
        q[:3] = [0.65, 0.0, 0.3]
        u = q[3:].copy()
        u[0], u[3] = -0.3, 0.3
        u = np.clip(u + 0.05 * rng.normal(size=cm.n_robot), cm.lower, cm.upper)
        out.append(cm.exact_step(q, u).q_next.tobytes())
        step = plan_contact(cm, task, q, task.goal, u)
        out.append(b"" if step is None else step.u.tobytes() + step.q_next.tobytes())
    return out


def test_contact_steps_do_not_depend_on_the_thread(cm, task):
    """The same steps on the main thread and on a fresh one. With ProxSuite's vectorised builds
    their last bits depended on the thread's addresses: on the main thread, whose stack the
    kernel places at random, they changed from process to process (measured: 31 of 40 exact
    steps differed from a fresh thread's in about half of the processes; this test failed in 3
    of 6 runs before factory/contact/solvers.py loaded the portable build)."""
    ref = _contact_bits(cm, task)
    got: list[list[bytes]] = []
    t = threading.Thread(target=lambda: got.append(_contact_bits(cm, task)))
    t.start()
    t.join()
    assert sum(a != b for a, b in zip(got[0], ref)) == 0


def _arrays(demo) -> dict[str, np.ndarray]:
    return {
        k: np.concatenate([getattr(e, k) for e in demo.rollout.episodes])
        for k in ("object_pose", "robot_q", "action", "plan_object_pose", "plan_robot_q")
    }


def test_a_demo_after_another_on_the_same_models_is_the_demo_on_fresh_ones(task):
    """What a worker does (workers/shard.py caches the task, ContactModel and MuJoCo world per
    process): demo B after demo A on the cached models gives B's arrays on fresh models. Closed
    loop, so the rollout replans with the cached ContactModel too."""
    cfg = RolloutConfig(execution="closed-loop")
    cm, world = ContactModel(task.scene), build_mujoco_world(task.scene)
    a_seed, b_seed = 6558637776629615, 11597181391079  # two quick demos (a few seconds each)
    make_demo(task, "greedy", a_seed, cm=cm, world=world, rollout_cfg=cfg)
    after = _arrays(make_demo(task, "greedy", b_seed, cm=cm, world=world, rollout_cfg=cfg))
    fresh = _arrays(make_demo(task, "greedy", b_seed, rollout_cfg=cfg))
    assert {k: v.shape for k, v in after.items()} == {k: v.shape for k, v in fresh.items()}
    assert [k for k in after if not np.array_equal(after[k], fresh[k])] == []
