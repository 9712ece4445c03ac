"""A version's arrays: the chosen demos' episodes joined from the shard files into the store's
layout, written into staging with the views, and checked against the manifest's counts."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from factory.data.entropy import Grid, entropy_report
from factory.data.format import VIEWS, count_problems, field_stats
from factory.data.store import write_layout
from factory.data.views import dataset_views
from schemas.job import JobSpec
from schemas.manifest import DatasetViews, ManifestBody
from workers.errors import JobFailed
from workers.shard import load_shard


@dataclass(frozen=True)
class Layout:
    """A version's arrays as the store lays them out (factory.data.store.write_layout)."""

    data: dict[str, np.ndarray]
    meta: dict[str, np.ndarray]  # the episode index
    plan: dict[str, np.ndarray]
    extra: dict[str, np.ndarray]  # per-demo arrays (meta/demo_*)

    def arrays(self) -> dict[str, np.ndarray]:
        """ "group/name" -> array (what count_problems reads)."""
        out = {f"data/{k}": v for k, v in self.data.items()}
        out.update({f"meta/{k}": v for k, v in {**self.meta, **self.extra}.items()})
        out.update({f"plan/{k}": v for k, v in self.plan.items()})
        return out


def write_version(
    staging,
    task,
    layout: Layout,
    attempts: list[int],
    body: Callable[[], ManifestBody],
    stage: Callable[[str], None] = lambda name: None,
) -> dict:
    """Write a version's arrays and views into its staging and return its manifest (JSON), once
    the manifest's counts agree with the arrays: what a job and a derivation both publish.
    `stage(name)` runs before each step (a job's cancel and lease checks)."""
    stage("layout")
    write_layout(staging.dataset, layout.data, layout.meta, layout.plan, layout.extra)
    stage("views")
    views = DatasetViews.model_validate(dataset_views(task, layout.data, layout.meta, layout.plan, attempts))
    staging.write_document(VIEWS, views.model_dump(mode="json"))
    stage("manifest")
    manifest = body().model_dump(mode="json")
    problems = count_problems(manifest, layout.arrays(), views.model_dump(mode="json"))
    if problems:  # a bug, not bad luck: never publish a version whose counts lie
        raise JobFailed(f"the assembled version is inconsistent: {'; '.join(problems)}")
    return manifest


def layout_figures(task, layout: Layout) -> tuple[dict, dict]:
    """What every manifest states of its arrays: the entropy report and each array's statistics."""
    data, meta = layout.data, layout.meta
    ent = entropy_report(
        data["object_pose"],
        meta["episode_ends"],
        meta["episode_demo"],
        meta["episode_contact_end"],
        task.progress_distance,
        Grid.covering(task.pose_lb, task.pose_ub, task.entropy_cell_size),
        task.action_horizon,
        task.planar,
    )
    fields = {f"data/{k}": field_stats(v) for k, v in data.items()}
    fields.update({f"plan/{k}": field_stats(v) for k, v in layout.plan.items()})
    fields.update({f"meta/{k}": field_stats(v) for k, v in {**meta, **layout.extra}.items()})
    return ent, fields


def assemble(spec: JobSpec, staging, taken: list[dict]) -> Layout:
    """Concatenate the chosen demos' episodes from the shard files into the published layout."""
    index = {s["attempt"]: i for i, s in enumerate(taken)}
    last_shard = taken[-1]["attempt"] // spec.shard_size
    parts: dict[str, list[np.ndarray]] = {
        k: [] for k in ("object_pose", "robot_q", "action", "plan_object_pose", "plan_robot_q")
    }
    lengths: list[int] = []
    demo: list[int] = []
    contact_off: list[int] = []
    for k in range(last_shard + 1):
        sh = load_shard(staging.shards_dir, k)
        ends = sh["episode_ends"]
        starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
        for e, att in enumerate(sh["episode_attempt"]):
            if int(att) not in index:
                continue
            a, b = starts[e], ends[e]
            for name in parts:
                parts[name].append(sh[name][a:b])
            lengths.append(int(b - a))
            demo.append(index[int(att)])
            contact_off.append(int(sh["episode_contact_end"][e] - a))
    ends = np.cumsum(lengths).astype(np.int64)
    starts = ends - np.array(lengths, np.int64)
    cat = {k: np.concatenate(v).astype(np.float32) for k, v in parts.items()}
    data = {"object_pose": cat["object_pose"], "robot_q": cat["robot_q"], "action": cat["action"]}
    meta = {
        "episode_ends": ends,
        "episode_demo": np.array(demo, np.int64),
        "episode_contact_end": starts + np.array(contact_off, np.int64),
    }
    plan = {
        "object_pose": cat["plan_object_pose"],
        "robot_q": cat["plan_robot_q"],
        "action": cat["action"],
        "episode_ends": ends.copy(),
    }
    extra = {
        "demo_seed": np.array([s["demo_seed"] for s in taken], np.int64),
        "demo_attempt": np.array([s["attempt"] for s in taken], np.int64),
        "demo_goal": np.array([s["goal"] for s in taken], np.float64),
    }
    return Layout(data, meta, plan, extra)
