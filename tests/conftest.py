import numpy as np
import pytest
import torch

# One intra-op thread: on a shared 2-core machine torch's OpenMP threads spin against other
# processes and a tiny model's step slows from ~60 ms to ~1.5 s (measured).
torch.set_num_threads(1)

from factory.contact import ContactModel  # noqa: E402 (after the thread setting)
from factory.tasks import get_task  # noqa: E402


@pytest.fixture(scope="session")
def task():
    return get_task("iiwa_bimanual")


@pytest.fixture(scope="session")
def cm(task):
    return ContactModel(task.scene)


@pytest.fixture
def squeeze(cm):
    """A configuration with both arms beside the cylinder and a command squeezing it."""
    q = np.zeros(cm.nq)
    q[:3] = [0.65, 0.0, 0.3]
    u = q[3:].copy()
    u[0], u[3] = -0.3, 0.3
    return q, u


@pytest.fixture
def arms_away(cm):
    """Arms swung away from each other and from the cylinder: no pair within the tolerance."""
    q = np.zeros(cm.nq)
    q[:3] = [0.65, 0.0, 0.0]
    q[3], q[6] = 1.6, -1.6
    return q


@pytest.fixture(scope="session")
def ray_info(tmp_path_factory):
    """One embedded Ray for the session, started here in the main thread: Ray's helper processes
    die with the thread that started them, and a TestClient runs the app's lifespan in a
    short-lived thread."""
    from workers.ray_runtime import ensure_ray

    return ensure_ray(tmp_path_factory.mktemp("ray"), num_cpus=2)


@pytest.fixture(scope="session", autouse=True)
def _shutdown_ray_at_exit():
    """Tests that start an embedded Ray share one per session; stop it (and its agents) at the end."""
    yield
    from workers.ray_runtime import shutdown_ray

    shutdown_ray()


@pytest.fixture(scope="session")
def tiny_dataset(ray_info, tmp_path_factory):
    """A published 2-demo greedy dataset: (store, version)."""
    from factory.store import Store
    from schemas.job import JobSpec
    from workers.job import run_job

    store = Store(tmp_path_factory.mktemp("tinyds"))
    res = run_job(JobSpec(num_demos=2, seed=3, shard_size=1, workers=2), store.home)
    return store, res.version


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_dataset, tmp_path_factory):
    """best.pt of a tiny-preset run on the tiny dataset (seconds to train)."""
    from trainer.config import preset
    from trainer.train import Trainer

    store, version = tiny_dataset
    tr = Trainer(
        store,
        version,
        preset("tiny", seed=2),
        tmp_path_factory.mktemp("tinyck"),
        {"code_version": {"git_commit": "test"}},
    )
    return tr.run()
