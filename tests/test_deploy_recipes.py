"""The deployment recipes in deploy/ (Dockerfiles, the `ray up` config, the KubeRay manifest and
the walkthrough) checked for syntax and for agreeing with the code: no image is built and no cloud
is reached here, so these are the checks that can run offline."""

from __future__ import annotations

import argparse
import ast
import contextlib
import copy
import fnmatch
import inspect
import io
import json
import re
import shlex
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.version import Version

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
CLUSTER = DEPLOY / "ray" / "cluster.yaml"
RAYCLUSTER = DEPLOY / "k8s" / "raycluster.yaml"
SECRET = DEPLOY / "k8s" / "s3-secret.example.yaml"
README = DEPLOY / "README.md"
DOCKERFILES = {"cpu": DEPLOY / "docker" / "factory.Dockerfile", "trainer": DEPLOY / "docker" / "trainer.Dockerfile"}
HOME_URL = "s3://BUCKET/factory"  # the one dataset-home placeholder of every recipe
# Being added to the CLIs alongside these recipes: checked once they exist, tolerated until then.
PENDING = {("factory", "datasets", "gc"), ("trainer", "--workers")}

PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def _load_yaml(path: Path) -> list:
    return [d for d in yaml.safe_load_all(path.read_text()) if d is not None]


# --- shell commands, as written in the README's code blocks and the configs -------------------
def _shell_lines(script: str) -> list[str]:
    """Logical lines of a shell script: continuations joined, comments and heredoc bodies dropped."""
    lines: list[str] = []
    heredoc_end: str | None = None
    pending = ""
    for raw in script.splitlines():
        if heredoc_end is not None:
            if raw.strip() == heredoc_end:
                heredoc_end = None
            continue
        line = pending + raw
        if line.rstrip().endswith("\\"):
            pending = line.rstrip()[:-1] + " "
            continue
        pending = ""
        if m := re.search(r"<<-?\s*'?(\w+)'?", line):
            heredoc_end = m.group(1)
        if line.strip() and not line.lstrip().startswith("#"):
            lines.append(line)
    return lines


def _segments(line: str) -> list[list[str]]:
    """The simple commands of one line: words split at ;, &&, |, &, redirections and parentheses."""
    lex = shlex.shlex(line, posix=True, punctuation_chars=True)
    lex.whitespace_split = True
    lex.commenters = "#"
    out: list[list[str]] = [[]]
    for tok in lex:
        if tok and all(c in "();<>|&" for c in tok):
            out.append([])
        else:
            out[-1].append(tok)
    return [s for s in out if s]


def _cli_calls(script: str) -> list[list[str]]:
    """Every `factory ...` / `trainer ...` invocation in a script, as argv lists (program first).

    Found where a command starts (after VAR=value, nohup or exec), after `--` (`ray job submit --
    trainer ...`), after the CPU image in `docker run`, and inside `ray exec <config> '<command>'`.
    """
    calls = []
    for line in _shell_lines(script):
        for words in _segments(line):
            if words[:2] == ["ray", "exec"] and len(words) > 3:
                calls += _cli_calls(words[3])
                continue
            i = 0
            while i < len(words) and (re.match(r"^[A-Z_][A-Z0-9_]*=", words[i]) or words[i] in ("nohup", "exec")):
                i += 1
            for j in range(i, len(words)):
                if words[j] in ("factory", "trainer") and (
                    j == i or words[j - 1] == "--" or words[j - 1].endswith("contact-factory:cpu")
                ):
                    calls.append(words[j:])
                    break
    return calls


def _code_blocks(markdown: str) -> list[str]:
    return re.findall(r"^```(?:sh|bash|console)?\n(.*?)^```", markdown, flags=re.S | re.M)


def _readme_scripts() -> list[str]:
    return _code_blocks(README.read_text())


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _check_factory_call(argv: list[str]) -> None:
    """Parse (not run) a `factory` command line with the real parser: subcommands and flags."""
    from api.cli import build_parser

    parser = build_parser()
    sub = _subparsers(parser).get(argv[1]) if len(argv) > 1 else None
    if sub is not None and len(argv) > 2 and ("factory", argv[1], argv[2]) in PENDING:
        if argv[2] not in _subparsers(sub):
            return
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            parser.parse_args(argv[1:])
        except SystemExit as e:
            pytest.fail(f"`{shlex.join(argv)}` does not parse (exit {e.code}): {err.getvalue().strip()}")


def _trainer_options() -> set[str]:
    from trainer.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    return set(re.findall(r"(?<![\w-])--[a-z][a-z-]*", out.getvalue()))


def _check_trainer_call(argv: list[str], options: set[str]) -> None:
    assert argv[1:2] != ["eval"], "only `trainer` (training) commands are expected in the recipes"
    for tok in argv[1:]:
        flag = tok.split("=", 1)[0]
        if flag.startswith("--") and flag not in options and ("trainer", flag) not in PENDING:
            pytest.fail(f"`{shlex.join(argv)}`: trainer has no option {flag}")


def _config_scripts() -> list[str]:
    """The shell commands of the two cluster configs (what they run in the containers)."""
    cfg = _load_yaml(CLUSTER)[0]
    scripts = [c for key in ("head_start_ray_commands", "worker_start_ray_commands") for c in cfg[key]]
    for c in _all_containers(_load_yaml(RAYCLUSTER)[0]):
        scripts += [shlex.join(c.get("command", []))] + list(c.get("args", []))
    return scripts


# --- the `ray up` cluster config ----------------------------------------------------------------
def test_ray_cluster_config_has_what_ray_up_requires():
    (cfg,) = _load_yaml(CLUSTER)
    assert cfg["cluster_name"] == "contact-factory"
    assert cfg["provider"]["type"] == "aws" and cfg["provider"]["region"] == "us-east-1"
    types = cfg["available_node_types"]
    assert cfg["head_node_type"] in types
    for name, nt in types.items():
        assert isinstance(nt["node_config"], dict) and isinstance(nt["resources"], dict), name
        assert nt["node_config"]["InstanceType"], name
        # Credentials come from the instance profile, never from keys in the file.
        assert "IamInstanceProfile" in nt["node_config"], name
        if name != cfg["head_node_type"]:
            assert 0 <= nt["min_workers"] <= nt["max_workers"], name
    workers = [nt for n, nt in types.items() if n != cfg["head_node_type"]]
    # The global cap is the sum of the per-type caps (the comment in the file says so).
    assert cfg["max_workers"] == sum(nt["max_workers"] for nt in workers)
    assert types["cpu_worker"]["node_config"]["InstanceType"] == "c6i.8xlarge"
    assert types["gpu_worker"]["node_config"]["InstanceType"] == "g5.xlarge"


def test_ray_cluster_config_validates_against_rays_schema():
    """The schema `ray up` validates with, shipped inside the installed Ray."""
    jsonschema = pytest.importorskip("jsonschema")
    import ray.autoscaler

    schema = json.loads((Path(ray.autoscaler.__file__).parent / "ray-schema.json").read_text())
    (cfg,) = _load_yaml(CLUSTER)
    jsonschema.validate(cfg, schema)


def test_ray_cluster_config_passes_ray_ups_offline_checks():
    """What `ray up` does before it calls AWS: merge the provider defaults, check docker, validate."""
    try:
        from ray.autoscaler._private.util import prepare_config, validate_config
    except ImportError:  # a private module; the schema test above still runs
        pytest.skip("ray.autoscaler._private.util moved in this Ray version")
    (cfg,) = _load_yaml(CLUSTER)
    validate_config(prepare_config(copy.deepcopy(cfg)))


def test_ray_cluster_commands_and_images_agree_with_the_dockerfiles():
    (cfg,) = _load_yaml(CLUSTER)
    head, worker = cfg["head_start_ray_commands"], cfg["worker_start_ray_commands"]
    start = next(c for c in head if "ray start --head" in c)
    assert "--port=6379" in start and "--dashboard-host=127.0.0.1" in start
    assert "--autoscaling-config=~/ray_bootstrap_config.yaml" in start
    assert any("ray start --address=$RAY_HEAD_IP:6379" in c for c in worker)
    # The service is stopped before `ray stop` (its driver would lose the cluster), started after Ray.
    serve = next(i for i, c in enumerate(head) if "factory serve" in c)
    assert head.index("ray stop") < head.index(start) < serve
    assert "factory-serve.pid" in head[0] and "kill" in head[0]
    # Ray runs each image as `docker run ... <image> bash`: an image with an ENTRYPOINT needs it reset.
    images = {"head": cfg["docker"]["image"]}
    options = {"head": cfg["docker"].get("run_options", [])}
    for name, nt in cfg["available_node_types"].items():
        d = nt.get("docker", {})
        images[name] = d.get("worker_image", cfg["docker"]["image"])
        options[name] = options["head"] + d.get("worker_run_options", [])
    for name, image in images.items():
        tag = image.rsplit(":", 1)[1]
        df = parse_dockerfile(DOCKERFILES[tag])
        if df.last("ENTRYPOINT") is not None:
            assert "--entrypoint=" in options[name], f"{name} runs {image}, whose ENTRYPOINT would take `bash`"
    assert images["gpu_worker"].endswith(":trainer") and "--gpus all" in options["gpu_worker"]
    assert images["head"].endswith(":cpu") and images["cpu_worker"].endswith(":cpu")
    envs = dict(o.split(" ", 1)[1].split("=", 1) for o in options["head"] if o.startswith("--env "))
    assert envs["FACTORY_HOME"] == HOME_URL and envs["AWS_REGION"] == cfg["provider"]["region"]


# --- the KubeRay manifest -----------------------------------------------------------------------
def _all_containers(rc: dict) -> list[dict]:
    specs = [rc["spec"]["headGroupSpec"]] + rc["spec"]["workerGroupSpecs"]
    return [c for s in specs for c in s["template"]["spec"]["containers"]]


def test_kuberay_manifest_structure():
    (rc,) = _load_yaml(RAYCLUSTER)
    assert rc["apiVersion"] == "ray.io/v1" and rc["kind"] == "RayCluster"
    ray_req = next(Requirement(d) for d in PYPROJECT["project"]["dependencies"] if d.startswith("ray"))
    assert Version(rc["spec"]["rayVersion"]) in ray_req.specifier  # a version the project accepts
    head = rc["spec"]["headGroupSpec"]
    groups = rc["spec"]["workerGroupSpecs"]
    # The CRD types rayStartParams as map[string]string: an unquoted 0 or true is refused.
    for params in [head["rayStartParams"]] + [g["rayStartParams"] for g in groups]:
        assert all(isinstance(v, str) for v in params.values()), params
    assert head["rayStartParams"]["dashboard-host"] == "127.0.0.1"
    dns_label = re.compile(r"^[a-z0-9]([-a-z0-9]*[a-z0-9])?$")
    for c in _all_containers(rc):
        assert dns_label.match(c["name"]) and c["image"], c["name"]
        for kind in ("requests", "limits"):
            assert {"cpu", "memory"} <= set(c["resources"][kind]), (c["name"], kind)
    assert head["template"]["spec"]["containers"][0]["image"].endswith(":cpu")
    by_name = {}
    for g in groups:
        assert dns_label.match(g["groupName"])
        assert 0 <= g["minReplicas"] <= g["replicas"] <= g["maxReplicas"], g["groupName"]
        by_name[g["groupName"]] = g["template"]["spec"]["containers"][0]
    assert set(by_name) == {"cpu", "gpu"}
    assert by_name["cpu"]["image"].endswith(":cpu")
    assert by_name["gpu"]["image"].endswith(":trainer")
    assert by_name["gpu"]["resources"]["limits"]["nvidia.com/gpu"] >= 1
    assert groups[0]["maxReplicas"] == 16 and groups[0]["replicas"] == 2


def test_kuberay_pods_get_the_home_and_credentials_but_no_literal_secret():
    (rc,) = _load_yaml(RAYCLUSTER)
    (secret,) = _load_yaml(SECRET)
    assert secret["kind"] == "Secret" and {"AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_REGION"} <= set(
        secret["stringData"]
    )
    assert secret["stringData"]["AWS_ACCESS_KEY_ID"] == secret["stringData"]["AWS_SECRET_ACCESS_KEY"] == "REPLACE_ME"
    for c in _all_containers(rc):
        env = {e["name"]: e for e in c.get("env", [])}
        assert env["FACTORY_HOME"]["value"] == HOME_URL, c["name"]
        refs = [e["secretRef"]["name"] for e in c.get("envFrom", []) if "secretRef" in e]
        assert refs == [secret["metadata"]["name"]], c["name"]
        for name, e in env.items():
            if re.search(r"SECRET|TOKEN|PASSWORD|ACCESS_KEY", name):
                assert "value" not in e, f"{c['name']}: {name} is written into the manifest"


def test_kuberay_job_service_shares_the_head_nodes_ray_sockets():
    """A Ray driver in a second container needs the raylet's sockets (/tmp/ray) and the object
    store (/dev/shm) of the Ray container, and the GCS address from the downward API."""
    (rc,) = _load_yaml(RAYCLUSTER)
    ray_head, service = rc["spec"]["headGroupSpec"]["template"]["spec"]["containers"]
    assert not ray_head.get("command"), "KubeRay must generate the Ray container's command"

    def mounts(c: dict) -> dict[str, str]:
        return {m["mountPath"]: m["name"] for m in c["volumeMounts"]}

    assert mounts(service)["/tmp/ray"] == mounts(ray_head)["/tmp/ray"]
    assert mounts(service)["/dev/shm"] == mounts(ray_head)["/dev/shm"]
    names = [e["name"] for e in service["env"]]
    env = {e["name"]: e for e in service["env"]}
    assert env["POD_IP"]["valueFrom"]["fieldRef"]["fieldPath"] == "status.podIP"
    # Kubernetes expands $(VAR) only from variables defined earlier in the list.
    assert env["RAY_ADDRESS"]["value"] == "$(POD_IP):6379" and names.index("POD_IP") < names.index("RAY_ADDRESS")
    assert any("factory serve" in a for a in service["args"])


# --- the Dockerfiles ----------------------------------------------------------------------------
KEYWORDS = {
    "FROM", "RUN", "CMD", "LABEL", "EXPOSE", "ENV", "ADD", "COPY", "ENTRYPOINT", "VOLUME", "USER",
    "WORKDIR", "ARG", "ONBUILD", "STOPSIGNAL", "HEALTHCHECK", "SHELL",
}  # fmt: skip


@dataclass
class Dockerfile:
    instructions: list[tuple[str, str, int]]  # (keyword, arguments, first line number)

    def all(self, keyword: str) -> list[str]:
        return [args for kw, args, _ in self.instructions if kw == keyword]

    def last(self, keyword: str) -> str | None:
        found = self.all(keyword)
        return found[-1] if found else None

    def args(self) -> dict[str, str]:
        return dict(_pairs(a) for a in self.all("ARG") if "=" in a)

    def env(self) -> dict[str, str]:
        out: dict[str, str] = {}
        for a in self.all("ENV"):
            words = shlex.split(a)
            if all("=" in w for w in words):
                out.update(_pairs(w) for w in words)
            else:  # the legacy `ENV key value` form
                out[words[0]] = " ".join(words[1:])
        return out


def _pairs(word: str) -> tuple[str, str]:
    k, _, v = word.partition("=")
    return k.strip(), v.strip().strip('"')


def parse_dockerfile(path: Path) -> Dockerfile:
    """Instructions per the Dockerfile reference: `#` comment lines (also inside a continuation,
    where Docker drops them), blank lines, and backslash continuations; keywords case-insensitive."""
    instructions: list[tuple[str, str, int]] = []
    buf, start = "", 0
    for n, raw in enumerate(path.read_text().splitlines(), 1):
        if not raw.strip() or raw.lstrip().startswith("#"):
            continue
        if not buf:
            start = n
        line = raw.rstrip()
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        keyword, _, args = (buf + line).strip().partition(" ")
        assert keyword.upper() in KEYWORDS, f"{path.name}:{start}: unknown instruction {keyword!r}"
        instructions.append((keyword.upper(), " ".join(args.split()), start))
        buf = ""
    assert not buf, f"{path.name}: ends inside a continuation"
    return Dockerfile(instructions)


def _dockerignored(rel: str) -> bool:
    patterns = [p.strip() for p in (ROOT / ".dockerignore").read_text().splitlines()]
    patterns = [p for p in patterns if p and not p.startswith("#")]
    assert not any(p.startswith("!") for p in patterns), "this check does not handle exceptions"
    parts = Path(rel).parts
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    return any(fnmatch.fnmatchcase(p, pat.rstrip("/")) for p in prefixes for pat in patterns)


def _exec_form(args: str) -> list[str]:
    value = json.loads(args)
    assert isinstance(value, list) and value and all(isinstance(v, str) for v in value), args
    return value


@pytest.mark.parametrize("tag", sorted(DOCKERFILES))
def test_dockerfile_parses_and_copies_what_pip_install_needs(tag):
    df = parse_dockerfile(DOCKERFILES[tag])
    kws = [kw for kw, _, _ in df.instructions]
    first = next(i for i, kw in enumerate(kws) if kw != "ARG")
    assert kws[first] == "FROM" and kws.count("FROM") == 1
    # The base image (an ARG default) runs the Python the project requires.
    base = re.sub(r"\$\{?(\w+)\}?", lambda m: df.args()[m.group(1)], df.all("FROM")[0])
    m = re.match(r"python:(\d+\.\d+)", base)
    assert m and m.group(1) + ".0" in SpecifierSet(PYPROJECT["project"]["requires-python"]), base
    copied = set()
    for args in df.all("COPY"):
        words = [w for w in shlex.split(args) if not w.startswith("--")]
        for src in words[:-1]:
            assert (ROOT / src).exists(), f"COPY {src}: no such path in the repository"
            assert not _dockerignored(src), f"COPY {src}: excluded by .dockerignore"
            copied.add(src)
    # `pip install .` silently leaves out a package whose folder was not copied.
    packages = {p.rstrip("*") for p in PYPROJECT["tool"]["setuptools"]["packages"]["find"]["include"]}
    assert packages | {"pyproject.toml"} <= copied
    run = " ".join(df.all("RUN"))
    assert "pip install" in run and '--extra-index-url "${TORCH_INDEX}" .' in run
    # rsync: `ray up` copies its bootstrap files into the container; wget: KubeRay's probes.
    install = re.search(r"apt-get install (.*?)(&&|$)", run)
    assert install, "no apt-get install"
    apt = set(install.group(1).split())
    assert {"libegl1", "libgl1", "libglib2.0-0", "libegl-mesa0", "rsync", "wget"} <= apt
    env = df.env()
    assert env["MUJOCO_GL"] == "egl"
    assert env["HOME"] == "/home/" + (df.last("USER") or "")  # Ray places ~/ray_bootstrap_* by $HOME
    assert df.last("USER") not in (None, "root", "0")
    scripts = PYPROJECT["project"]["scripts"]
    for kw in ("CMD", "ENTRYPOINT"):
        for args in df.all(kw):
            prog = _exec_form(args)[0]
            assert prog.startswith("-") or prog in scripts, f"{kw} {args}: no such console script"


def test_the_two_images_have_their_roles():
    cpu, trainer = parse_dockerfile(DOCKERFILES["cpu"]), parse_dockerfile(DOCKERFILES["trainer"])
    # No ENTRYPOINT in the CPU image: `ray up` starts it as `docker run ... bash`.
    assert cpu.last("ENTRYPOINT") is None and _exec_form(cpu.last("CMD") or "") == ["factory", "--help"]
    from api.cli import main

    with contextlib.redirect_stdout(io.StringIO()), pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    assert {"8000", "6379", "8265"} <= set(" ".join(cpu.all("EXPOSE")).split())
    assert cpu.args()["TORCH_INDEX"].endswith("/whl/cpu")
    assert _exec_form(trainer.last("ENTRYPOINT") or "") == ["trainer"]
    assert re.search(r"/whl/cu\d+$", trainer.args()["TORCH_INDEX"])
    # NVIDIA's EGL (for `trainer eval` videos) is mounted only with the graphics capability.
    assert "graphics" in trainer.env()["NVIDIA_DRIVER_CAPABILITIES"].split(",")
    assert "NVIDIA_VISIBLE_DEVICES" not in trainer.env()
    ignored = [".venv", ".git", "factory-data", "api/__pycache__", "contact_factory.egg-info"]
    assert all(_dockerignored(p) for p in ignored)


# --- the walkthrough ----------------------------------------------------------------------------
def test_readme_job_body_is_a_valid_job_spec():
    from schemas.job import JobSpec

    bodies, auth = [], []
    for script in _readme_scripts():
        for line in _shell_lines(script):
            for words in _segments(line):
                if words[0] == "curl" and any(w.endswith("/jobs") for w in words) and "-d" in words:
                    bodies.append(words[words.index("-d") + 1])
                    auth += [
                        words[i + 1] for i, w in enumerate(words[:-1]) if w == "-H" and "Authorization" in words[i + 1]
                    ]
    assert bodies, "no `curl ... /jobs -d '<body>'` in deploy/README.md"
    for body in bodies:
        spec = JobSpec.model_validate(json.loads(body))
        assert spec.task == "iiwa_bimanual" and spec.num_demos == 100 and spec.workers == 32
    # The header and variable the service reads: api/app.py's TOKEN_ENV (read from the source, as
    # importing the app is slow) and TokenGuard's `Authorization: Bearer <token>`.
    from api.security import TokenGuard

    tree = ast.parse((ROOT / "api" / "app.py").read_text())
    token_env = next(
        ast.literal_eval(n.value)
        for n in tree.body
        if isinstance(n, ast.Assign) and getattr(n.targets[0], "id", None) == "TOKEN_ENV"
    )
    assert auth == [f"Authorization: Bearer ${token_env}"]
    assert "authorization" in inspect.signature(TokenGuard.__call__).parameters
    assert TokenGuard("127.0.0.1", "t0k", token_env).ok("Bearer t0k")


def test_every_cli_command_in_the_recipes_exists():
    """`factory ...` lines parse with the real argument parser (subcommands and flags);
    `trainer ...` flags are among those `trainer --help` lists."""
    calls = [c for s in _readme_scripts() + _config_scripts() for c in _cli_calls(s)]
    seen = {tuple(c[:3]) if c[0] == "factory" else (c[0],) for c in calls}
    # The ones this test is known to check (a regex miss would otherwise pass silently).
    expected = {
        ("factory", "plan", "--task"),
        ("factory", "serve", "--host"),
        ("factory", "datasets", "list"),
        ("factory", "datasets", "show"),
        ("factory", "datasets", "verify"),
        ("factory", "datasets", "gc"),
        ("trainer",),
    }
    assert expected <= seen, expected - seen
    options = _trainer_options()
    for argv in calls:
        if argv[0] == "factory":
            _check_factory_call(argv)
            if argv[1] == "serve":  # `factory serve` refuses anything else without a token
                from api.security import is_loopback

                assert is_loopback(argv[argv.index("--host") + 1]), shlex.join(argv)
        else:
            _check_trainer_call(argv, options)
    # The configs hold the placeholder (filled in by the README's sed lines); the README's own
    # commands use the variable its step 1 exports.
    for argv in calls:
        if "--home" in argv:
            assert argv[argv.index("--home") + 1] in (HOME_URL, "s3://$BUCKET/factory"), shlex.join(argv)


def test_readme_fills_in_every_placeholder_of_the_file_it_copies():
    """The sed lines of the walkthrough replace each placeholder the recipe they copy contains."""
    text = README.read_text()
    for recipe in (CLUSTER, RAYCLUSTER):
        rel = str(recipe.relative_to(ROOT))
        body = "\n".join(ln for ln in recipe.read_text().splitlines() if not ln.lstrip().startswith("#"))
        placeholders = set(re.findall(r"<[a-z-]+>", body)) | ({"BUCKET"} & set(re.findall(r"\w+", body)))
        seds = [ln for s in _readme_scripts() for ln in _shell_lines(s) if ln.startswith("sed ") and rel in ln]
        assert len(seds) == 1, rel
        replaced = set(re.findall(r"-e [\"']s/([^/]+)/", seds[0]))
        assert placeholders == replaced, (rel, placeholders, replaced)
        assert all(f"`{p}`" in text for p in placeholders)  # and the README says what each is


def test_no_access_key_in_any_recipe():
    files = [p for p in DEPLOY.rglob("*") if p.is_file() and p.suffix != ".py" and "__pycache__" not in p.parts]
    files.append(ROOT / ".dockerignore")
    assert len(files) >= 7
    for p in files:
        text = p.read_text()
        assert not re.search(r"\b(AKIA|ASIA)[A-Z0-9]{16}\b", text), p
        assert not re.search(r"(?i)aws_secret_access_key\s*[:=]\s*['\"]?[A-Za-z0-9/+]{40}", text), p
