"""Contact-RRT (the paper's Algorithm 1): a tree over configurations grown by PlanContact and regrasps.

Each node keeps the smoothed linearisation at its nominal command, so the nearest node to a sampled
object subgoal is chosen by the reachability-aware Mahalanobis distance
    d(s; node) = (s - base)' (B_o B_o' + reg I)^-1 (s - base),
the ellipsoid {base + B_o du : |du| <= 1} being what one step from the node can reach.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from factory.contact import ContactModel, SolverError
from factory.errors import BadConfig, require_fraction, require_positive
from factory.planning.grasp import GraspConfig
from factory.planning.greedy import reached, transit_segment
from factory.planning.plan import CONTACT, Plan, Segment
from factory.planning.plan_contact import Linearization, PlanContactConfig, linearize, plan_contact
from factory.planning.regrasp import regrasp_of
from factory.planning.transit import TransitConfig
from factory.tasks import Task


@dataclass(frozen=True)
class RRTConfig:
    """Contact-RRT's budgets and sampling probabilities (the reference implementation's IiwaBimanual values)."""

    max_nodes: int = 6000  # the reference uses 3000: 74 % of 50 seeds reach the goal there, 94 % at 6000
    p_grasp: float = 0.3
    p_goal: float = 0.2
    regularization: float = 1e-3
    goal_fraction: float = 1.0  # the tree stops when a node meets this fraction of the success thresholds
    # PlanContact steps per extension toward one subgoal, each a node (1: the reference's extension).
    extend_steps: int = 1
    # The node a regrasp starts from: "random" (uniform over the tree, as the paper says) or
    # "nearest" (the node nearest a sampled subgoal, as the reference code does).
    grasp_parent: str = "random"
    # Extend from a new grasp node at once, toward a subgoal drawn for it: a grasp with the fingers
    # a gap from the object has a small B, so the reachability metric seldom picks it otherwise.
    extend_after_grasp: bool = False
    refine_steps: int = 15  # then PlanContact steps toward the goal itself from that node ...
    refine_fraction: float = 0.25  # ... until within this fraction (the greedy planner's target)
    refine_unreached: bool = False  # also refine from the closest node when the budget runs out
    # The reference RRT steers toward subgoals with the plain least-squares loss (W = 1) and no
    # squeeze penalty (with it, 3000 nodes reached the goal on 0 of 4 seeds; without, 2 of 4), and
    # one QP step per extension (the first trust region that improves): the
    # reference's extension, and each tree node costs one step.
    contact: PlanContactConfig = field(
        default_factory=lambda: PlanContactConfig(weights=(1.0,), squeeze_weight=0.0, selection="first")
    )
    grasp: GraspConfig = field(default_factory=GraspConfig)
    transit: TransitConfig = field(default_factory=TransitConfig)

    def __post_init__(self):
        require_positive(self, "max_nodes", "goal_fraction", "refine_fraction", "extend_steps")
        require_fraction(self, "p_grasp", "p_goal")
        if self.p_grasp + self.p_goal > 1:
            raise BadConfig(f"RRTConfig needs p_grasp + p_goal <= 1, got {self.p_grasp} + {self.p_goal}")
        if self.grasp_parent not in ("random", "nearest"):
            raise BadConfig(f"RRTConfig.grasp_parent must be 'random' or 'nearest', got {self.grasp_parent!r}")
        if self.regularization < 0 or self.refine_steps < 0:
            raise BadConfig("RRTConfig.regularization and refine_steps must be non-negative")


class Tree:
    """Nodes with parents, edge kinds and commands, and stacked metric data for nearest queries."""

    def __init__(self, n_obj: int, capacity: int, regularization: float, n_obj_v: int | None = None):
        self.q: list[np.ndarray] = []
        self.u_bar: list[np.ndarray] = []
        self.lin: list = []
        self.parent: list[int] = []
        self.edge_u: list = []
        self.grasps: dict[int, tuple] = {}  # node -> (Grasp, checked waypoints), for regrasp nodes
        n_v = n_obj if n_obj_v is None else n_obj_v
        self.free = n_v != n_obj  # a free object: poses [x, y, z, quaternion], tangents of 6
        self.base = np.zeros((capacity, n_obj))
        self.sigma_inv = np.zeros((capacity, n_v, n_v))
        self.reg = regularization

    def __len__(self) -> int:
        return len(self.q)

    def add(self, q, u_bar, lin: Linearization, parent: int, edge_u) -> int:
        k = len(self.q)
        self.q.append(q)
        self.u_bar.append(u_bar)
        self.lin.append(lin)
        self.parent.append(parent)
        self.edge_u.append(edge_u)  # None marks a regrasp edge
        n_v = self.sigma_inv.shape[1]
        Bo = lin.B[:n_v]
        self.base[k] = lin.base
        self.sigma_inv[k] = np.linalg.inv(Bo @ Bo.T + self.reg * np.eye(n_v))
        return k

    def distances(self, s: np.ndarray) -> np.ndarray:
        """Mahalanobis distance of subgoal s from every node's one-step reachable set."""
        n = len(self.q)
        d = local_differences(self.base[:n], s) if self.free else s[None, :] - self.base[:n]
        return np.einsum("ni,nij,nj->n", d, self.sigma_inv[:n], d)

    def nearest(self, s: np.ndarray) -> int:
        return int(np.argmin(self.distances(s)))

    def path_to(self, k: int) -> list[int]:
        out = []
        while k >= 0:
            out.append(k)
            k = self.parent[k]
        return out[::-1]


def local_differences(base: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Tangent vectors from free-object poses `base` (n, 7) to the pose s, in each pose's frame:
    [R' (p_s - p), log(R' R_s)]. This is the first-order (R3 x SO3) form of the SE(3) logarithm
    that B's rows use; it is batched, and as a nearest-node metric the difference does not matter.
    """
    R = Rotation.from_quat(base[:, 3:7])
    return np.hstack([R.inv().apply(s[:3] - base[:, :3]), (R.inv() * Rotation.from_quat(s[3:7])).as_rotvec()])


def contact_rrt(
    cm: ContactModel, task: Task, q0: np.ndarray, rng: np.random.Generator, cfg: RRTConfig = RRTConfig()
) -> Plan:
    """Grow the tree from q0 until a node reaches the goal or the node budget is spent."""
    n_o = cm.pm.n_obj_q
    q0 = np.asarray(q0, float)
    rg = regrasp_of(task)
    tree = Tree(n_o, cfg.max_nodes + cfg.refine_steps + 1, cfg.regularization, cm.pm.n_obj_v)
    tree.add(q0, q0[n_o:], linearize(cm, q0, q0[n_o:], cfg.contact), -1, None)
    goal_node = None
    while len(tree) < cfg.max_nodes and goal_node is None:
        if rng.random() < cfg.p_grasp:
            i = int(rng.integers(len(tree))) if cfg.grasp_parent == "random" else tree.nearest(_subgoal(task, rng, cfg))
            q_obj = tree.q[i][:n_o]
            grasp = rg.sample(cm, task, tree.q[i], rng, cfg)
            if grasp is None:
                continue
            q_obj = grasp.object_pose(q_obj)
            q_new = np.concatenate([q_obj, grasp.q])
            lin = _linearize_or_none(cm, q_new, grasp.q, cfg.contact)
            if lin is None:
                continue
            # The paper assumes every new grasp is reachable with the object held still; check it
            # now (measured: otherwise 3 of 10 reached trees could not be turned into a plan).
            way = rg.transit(cm, task, q_obj, tree.q[i][n_o:], grasp, rng, cfg)
            if way is None:
                continue
            k = tree.add(q_new, grasp.q, lin, i, None)
            tree.grasps[k] = (grasp, way)
            if reached(task, tree.q[k][:n_o], cfg.goal_fraction):
                goal_node = k
            if goal_node is not None or not cfg.extend_after_grasp:
                continue
            sub = _subgoal(task, rng, cfg)
        else:
            sub = _subgoal(task, rng, cfg)
            k = tree.nearest(sub)
        goal_node = _extend(cm, task, tree, k, sub, cfg)
    if goal_node is None:  # the closest node by the task's distance still gives a partial plan
        goal_node = int(np.argmin([task.progress_distance(q[:n_o]) for q in tree.q]))
        if cfg.refine_unreached:
            goal_node = _refine(cm, task, tree, goal_node, cfg)
    else:
        goal_node = _refine(cm, task, tree, goal_node, cfg)
    segments = extract_segments(cm, task, tree, tree.path_to(goal_node), rng, cfg)
    # A reached goal is judged by the tree's criterion; the refinement only tightens it.
    ok = reached(task, tree.q[goal_node][:n_o], cfg.goal_fraction)
    return Plan("rrt", q0, tuple(segments), ok, len(tree), {"nodes": len(tree)})


def _extend(cm: ContactModel, task: Task, tree: Tree, k: int, sub: np.ndarray, cfg: RRTConfig) -> int | None:
    """Up to `extend_steps` PlanContact steps from node k toward the subgoal, each a new node;
    returns the node that reached the goal, if one did."""
    n_o = cm.pm.n_obj_q
    for _ in range(cfg.extend_steps):
        if len(tree) >= cfg.max_nodes:
            break
        step = plan_contact(cm, task, tree.q[k], sub, tree.u_bar[k], cfg.contact, lin=tree.lin[k])
        if step is None:
            break
        lin = _linearize_or_none(cm, step.q_next, step.u, cfg.contact)
        if lin is None:
            break
        k = tree.add(step.q_next, step.u, lin, k, step.u)
        if reached(task, tree.q[k][:n_o], cfg.goal_fraction):
            return k
    return None


def _subgoal(task: Task, rng: np.random.Generator, cfg: RRTConfig) -> np.ndarray:
    return task.goal if rng.random() < cfg.p_goal else task.sample_subgoal(rng)


def _refine(cm: ContactModel, task: Task, tree: Tree, k: int, cfg: RRTConfig) -> int:
    """Once the tree is near the goal, PlanContact toward the goal itself (the paper's "straightforward
    path" at the end), as contact edges in the tree; returns the last node."""
    n_o = cm.pm.n_obj_q
    for _ in range(cfg.refine_steps):
        if reached(task, tree.q[k][:n_o], cfg.refine_fraction):
            break
        step = plan_contact(cm, task, tree.q[k], task.goal, tree.u_bar[k], cfg.contact, lin=tree.lin[k])
        if step is None or step.approach:
            break
        lin = _linearize_or_none(cm, step.q_next, step.u, cfg.contact)
        if lin is None:
            break
        k = tree.add(step.q_next, step.u, lin, k, step.u)
    return k


def _linearize_or_none(cm, q, u_bar, cfg) -> Linearization | None:
    try:
        return linearize(cm, q, u_bar, cfg)
    except SolverError:  # the contact QP cannot resolve this state: do not add it to the tree
        return None


def extract_segments(
    cm: ContactModel, task: Task, tree: Tree, path: list[int], rng: np.random.Generator, cfg: RRTConfig
) -> list[Segment]:
    """Split a root-to-goal path into contact segments and transits (repeated regrasps trimmed)."""
    n_o = cm.pm.n_obj_q
    segments: list[Segment] = []
    q = tree.q[path[0]]
    run_q: list[np.ndarray] = [q]
    run_u: list[np.ndarray] = []
    chain = []  # consecutive regrasps: (grasp, checked waypoints from the node before)
    for k in path[1:]:
        if tree.edge_u[k] is None:
            chain.append(tree.grasps[k])
            continue
        if chain:
            if run_u:
                segments.append(Segment(CONTACT, np.array(run_q), np.array(run_u)))
            # Trim repeated regrasps: straight to the last grasp if a transit gets there, else
            # through the checked transits of the chain.
            last = chain[-1][0]
            settled = last.object_pose(q[:n_o])
            way = regrasp_of(task).transit(cm, task, settled, q[n_o:], last, rng, cfg) if len(chain) > 1 else None
            if way is None:
                way = [chain[0][1][0]] + [p for _, w in chain for p in w[1:]]
            segments.append(transit_segment(np.concatenate([settled, q[n_o:]]), way, n_o))
            q = np.concatenate([settled, last.q])
            run_q, run_u, chain = [q], [], []
        run_q.append(tree.q[k])
        run_u.append(tree.edge_u[k])
        q = tree.q[k]
    if run_u:
        segments.append(Segment(CONTACT, np.array(run_q), np.array(run_u)))
    return segments
