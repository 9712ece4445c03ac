import numpy as np
import pytest
import torch

# One intra-op thread: on a shared 2-core machine torch's OpenMP threads spin against other
# processes and a tiny model's step slows from ~60 ms to ~1.5 s (measured).
torch.set_num_threads(1)


# The shared-artefact fixtures and report hook (tests/shared_artefacts.py).
pytest_plugins = ["shared_artefacts"]

from factory.contact import ContactModel  # noqa: E402 (after the thread setting)
from factory.tasks import get_task  # noqa: E402


@pytest.fixture(scope="session")
def recorded_here():
    """`check(recorded, packages)`: skip a recorded-bytes test where floating point may differ from
    the recording: other CPU features (numpy's dispatch) or another version of a numeric package.
    `recorded` holds `cpu_features` and `packages` as written with the golden file; `packages`
    maps each package to compare to the version in use (None: absent)."""

    def check(recorded: dict, packages: dict) -> None:
        from numpy._core._multiarray_umath import __cpu_features__  # numpy >= 2.0 (pyproject.toml)

        features = sorted(k for k, on in __cpu_features__.items() if on)
        differ = [k for k, v in packages.items() if v != recorded["packages"].get(k)]
        if features != recorded["cpu_features"] or differ:
            pytest.skip(
                f"recorded on other CPU features or packages ({', '.join(differ) or 'cpu features'}); "
                f"numpy {np.__version__}"
            )

    return check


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
    from cluster.ray_runtime import ensure_ray

    return ensure_ray(tmp_path_factory.mktemp("ray"), num_cpus=2)


@pytest.fixture(scope="session", autouse=True)
def _shutdown_ray_at_exit():
    """Tests that start an embedded Ray share one per session; stop it (and its agents) at the end."""
    yield
    from cluster.ray_runtime import shutdown_ray

    shutdown_ray()


@pytest.fixture(scope="session")
def shared_job(shared, request):
    """`shared_job(spec)`: (store, version) of a JobSpec's published dataset, generated once per
    test run on the session's Ray. Read it only: copy_version() makes a copy to change."""
    from factory.data.store import Store
    from workers.job import run_job

    def get(spec):
        def build(folder):
            request.getfixturevalue("ray_info")
            return run_job(spec, folder).version

        folder, version = shared.get(f"job-{spec.sha256()[:16]}", build)
        return Store(folder), version

    return get


@pytest.fixture(scope="session")
def tiny_dataset(shared_job):
    """A published 2-demo greedy dataset: (store, version)."""
    from schemas.job import JobSpec

    return shared_job(JobSpec(num_demos=2, seed=3, shard_size=1, workers=2))


@pytest.fixture(scope="session")
def tiny_hand_dataset(shared_job):
    """A published 2-demo AllegroHand-Yaw dataset (SE(3) object poses): (store, version)."""
    from schemas.job import JobSpec

    return shared_job(JobSpec(task="allegro_hand_yaw", num_demos=2, seed=3, shard_size=1, workers=2))


@pytest.fixture(scope="session")
def hand_checkpoint(shared, tiny_hand_dataset):
    """latest.pt of a tiny-preset run on the tiny hand dataset, with the task's horizons (10, 40)."""
    from factory.tasks import get_task
    from trainer.config import preset, with_task_horizons
    from trainer.train import Trainer

    store, version = tiny_hand_dataset

    def build(out):
        task = get_task(store.manifest(version)["task"])
        cfg = with_task_horizons(preset("tiny", seed=3, epochs=1), False, task.obs_horizon, task.action_horizon)
        Trainer(store, version, cfg, out, {"code_version": {"git_commit": "test"}}).run()
        return "latest.pt"

    folder, name = shared.get("hand-checkpoint", build)
    return folder / name


@pytest.fixture(scope="session")
def tiny_checkpoint(shared, tiny_dataset):
    """best.pt of a tiny-preset run on the tiny dataset (seconds to train)."""
    from trainer.config import preset
    from trainer.train import Trainer

    store, version = tiny_dataset

    def build(out):
        best = Trainer(store, version, preset("tiny", seed=2), out, {"code_version": {"git_commit": "test"}}).run()
        return best.relative_to(out).as_posix()

    folder, name = shared.get("tiny-checkpoint", build)
    return folder / name


@pytest.fixture(scope="session")
def s3_server(tmp_path_factory):
    """A real S3-compatible server (moto's, pure Python) on 127.0.0.1 with one bucket; the AWS
    variables point this process and its children at it. Yields the endpoint URL."""
    import logging
    import os

    import boto3
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # one line per request otherwise

    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    endpoint = f"http://{host}:{port}"
    env = {
        "AWS_ENDPOINT_URL": endpoint,
        "AWS_ALLOW_HTTP": "true",
        "AWS_REGION": "us-east-1",
        "AWS_ACCESS_KEY_ID": "factory-test",
        "AWS_SECRET_ACCESS_KEY": "factory-test-secret",
        # A bucket home's local state (its database, preview videos) in this run's temp folder,
        # not in ~/.cache, where runs and test processes would share it.
        "FACTORY_STATE_DIR": str(tmp_path_factory.mktemp("bucket-state")),
    }
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    boto3.client("s3", endpoint_url=endpoint, region_name="us-east-1").create_bucket(Bucket="factory-test")
    yield endpoint
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    server.stop()


@pytest.fixture
def bucket_home(s3_server, request):
    """A fresh home prefix in the test bucket for one test."""
    import re

    return f"s3://factory-test/{re.sub(r'[^a-z0-9]+', '-', request.node.name.lower()).strip('-')}"
