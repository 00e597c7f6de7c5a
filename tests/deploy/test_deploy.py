"""The container deployment's files: docker-compose.yml, deploy/Dockerfile, the generator, the
probe. The compose files are validated by Debian's ``docker-compose`` 1.29 (``docker-compose
config`` needs no engine) and the Dockerfile by the checks below; ``test_containers.py`` builds
the image and runs the compose file for real."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from fmlirl.common.config import load_settings
from fmlirl.server.settings import ServerSettings

if TYPE_CHECKING:
    from tests.deploy.conftest import Deploy
GRIDWORLD_GLOB = "data/fmlirl/Gridworld-v0/*.npz"
SHARD_TARGET = "/data/shard.npz"
SERVER_ADDRESS = "server:50051"

needs_compose = pytest.mark.skipif(shutil.which("docker-compose") is None,
                                   reason="docker-compose (Debian package, 1.29) is not installed: "
                                   "apt-get install docker-compose (.ci/run does)")


def _clean_env() -> dict[str, str]:
    """The environment without the compose file's interpolation variables (FML_*)."""
    return {k: v for k, v in os.environ.items() if not k.startswith("FML_")}


def compose_config(d: Deploy, *files: Path, stdin: str | None = None) -> subprocess.CompletedProcess[str]:
    """``docker-compose [-f FILE ...] config`` in the repository root (``-f -`` reads ``stdin``)."""
    args = ["docker-compose"]
    for f in files:
        args += ["-f", str(f)]
    if stdin is not None:
        args += ["-f", "-"]
    return subprocess.run([*args, "config"], cwd=d.root, input=stdin, capture_output=True, text=True,
                          env=_clean_env(), timeout=60)


def parse_yaml(text: str) -> Any:
    """Parse YAML with PyYAML: the test's own if importable, else docker-compose's interpreter's
    (docker-compose 1.29 is a Python program that depends on PyYAML); no new dependency."""
    try:
        import yaml  # type: ignore[import-untyped]

        return yaml.safe_load(text)
    except ImportError:
        pass
    exe = shutil.which("docker-compose")
    assert exe is not None
    with open(exe, "rb") as f:
        first = f.readline().decode(errors="replace").strip()
    if not first.startswith("#!") or "python" not in first:
        pytest.skip(f"no PyYAML here and {exe} is not a Python script: cannot parse its output")
    interpreter = shlex.split(first[2:])
    out = subprocess.run([*interpreter, "-c", "import json, sys, yaml; "
                          "json.dump(yaml.safe_load(sys.stdin), sys.stdout)"],
                         input=text, capture_output=True, text=True, timeout=60, check=True)
    return json.loads(out.stdout)


def resolved(d: Deploy, *files: Path, stdin: str | None = None) -> dict[str, Any]:
    proc = compose_config(d, *files, stdin=stdin)
    assert proc.returncode == 0, f"docker-compose config failed:\n{proc.stderr}"
    cfg = parse_yaml(proc.stdout)
    assert isinstance(cfg, dict)
    return cfg


def generate(d: Deploy, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(d.generator), *args], capture_output=True, text=True,
                          timeout=60, env=_clean_env())


def clients_of(cfg: dict[str, Any]) -> dict[str, Any]:
    return {name: svc for name, svc in cfg["services"].items() if name not in ("server", "credentials")}


def mounts_of(svc: dict[str, Any]) -> dict[str, tuple[str, str]]:
    """container path -> (host source, mode)."""
    out = {}
    for v in svc["volumes"]:
        parts = v.split(":")
        out[parts[1]] = (parts[0], parts[2] if len(parts) > 2 else "rw")
    return out


def check_federation(d: Deploy, cfg: dict[str, Any], n: int, env_id: str) -> list[Path]:
    """A server and ``n`` clients wired as deploy/README.md says; returns the mounted shards."""
    services = cfg["services"]
    assert set(services) == {"credentials", "server", *(f"client{i}" for i in range(n))}

    # The secure setup is the normal one: credentials made once on the host, mutual TLS.
    creds = services["credentials"]
    cmd = creds["command"]
    assert cmd[:4] == ["fml", "credentials", "init", "--out"]
    assert cmd[cmd.index("--clients") + 1] == ",".join(f"client{i}" for i in range(n))
    secrets_dir = mounts_of(creds)["/secrets"][0]
    assert Path(secrets_dir) == d.root / "deploy" / "secrets"
    assert "deploy/secrets/" in (d.root / ".gitignore").read_text().split()

    server = services["server"]
    settings = load_settings(ServerSettings, environ=server["environment"])  # unknown keys raise
    assert settings.host == "0.0.0.0" and settings.port == 50051
    assert settings.env == env_id
    assert settings.min_clients == n
    assert server["command"] == ["fml-server"]
    assert not settings.insecure and settings.credentials_dir == "/secrets"
    assert mounts_of(server)["/secrets"] == (f"{secrets_dir}/server", "ro")
    assert server["depends_on"]["credentials"]["condition"] == "service_completed_successfully"
    assert server["healthcheck"]["test"][:2] == ["CMD", "fml-healthcheck"]
    assert server["healthcheck"]["test"][-2:] == ["--credentials", "/secrets"]
    mounts = {v.split(":")[1]: v.split(":")[0] for v in server["volumes"]}
    assert "/runs" in mounts and mounts["/runs"] in cfg["volumes"], "the run dir needs a named volume"
    assert settings.run_dir.startswith("/runs/")
    assert server["restart"].startswith("on-failure")

    shards = []
    for i in range(n):
        name = f"client{i}"
        svc = services[name]
        cmd = svc["command"]
        flag = {cmd[k]: cmd[k + 1] for k in range(1, len(cmd) - 1) if cmd[k].startswith("--")}
        assert cmd[0] == "fml-client"
        assert flag == {"--data": SHARD_TARGET, "--server": SERVER_ADDRESS, "--client-id": name,
                        "--index": str(i), "--credentials": "/secrets"}
        assert "--insecure" not in cmd
        m = mounts_of(svc)
        assert set(m) == {SHARD_TARGET, "/secrets"}, f"{name} must mount its own shard and secrets only"
        assert m["/secrets"] == (f"{secrets_dir}/{name}", "ro")
        source, mode = m[SHARD_TARGET]
        assert mode == "ro"
        path = Path(source)
        assert path.is_file(), f"{name} mounts {source}, which does not exist"
        assert path.is_relative_to(d.root / "data")
        shards.append(path)
        assert "server" in svc["depends_on"]
        assert svc["restart"].startswith("on-failure")
        assert "environment" not in svc, "clients get every setting from the server"
    return shards


# --- the committed compose file ---------------------------------------------------------------

@needs_compose
def test_compose_file_validates_and_wires_server_and_three_clients(d: Deploy) -> None:
    cfg = resolved(d, d.compose)
    shards = check_federation(d, cfg, 3, "fmlirl/Gridworld-v0")
    assert len(set(shards)) == 3, "each client holds a different shard"
    assert shards == sorted((d.root / "data" / "fmlirl" / "Gridworld-v0").glob("*.npz"))


@needs_compose
def test_compose_services_and_volumes_listing(d: Deploy) -> None:
    def listing(flag: str) -> set[str]:
        proc = subprocess.run(["docker-compose", "-f", str(d.compose), "config", flag], cwd=d.root,
                              capture_output=True, text=True, env=_clean_env(), timeout=60)
        assert proc.returncode == 0, proc.stderr
        return set(proc.stdout.split())

    assert listing("--services") == {"credentials", "server", "client0", "client1", "client2"}
    assert listing("--volumes") == {"runs"}


@needs_compose
def test_round_count_is_overridable_at_up_time(d: Deploy) -> None:
    env = {**_clean_env(), "FML_ROUNDS": "3", "FML_LOCAL_STEPS": "2"}
    proc = subprocess.run(["docker-compose", "-f", str(d.compose), "config"], cwd=d.root, env=env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    server = parse_yaml(proc.stdout)["services"]["server"]["environment"]
    assert server["FMLIRL_ROUNDS"] == "3" and server["FMLIRL_LOCAL_STEPS"] == "2"
    assert server["FMLIRL_RUN_DIR"].endswith("-r3-t2"), "other settings: another run directory"


@needs_compose
def test_validator_rejects_a_broken_compose_file(d: Deploy, tmp_path: Path) -> None:
    bad = tmp_path / "bad.yml"
    bad.write_text('version: "3.8"\nservices:\n  server:\n    image: fmlirl\n    restart_when: x\n')
    proc = compose_config(d, bad)
    assert proc.returncode != 0 and "restart_when" in proc.stderr


def test_committed_compose_file_is_the_generator_output(d: Deploy) -> None:
    proc = generate(d, "3", GRIDWORLD_GLOB)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == d.compose.read_text(), (
        f"docker-compose.yml is stale: python deploy/make_compose.py 3 '{GRIDWORLD_GLOB}' "
        "> docker-compose.yml")


# --- the generator ----------------------------------------------------------------------------

@needs_compose
def test_generator_five_clients_validate(d: Deploy) -> None:
    proc = generate(d, "5", GRIDWORLD_GLOB)
    assert proc.returncode == 0, proc.stderr
    assert "3 shards for 5 clients" in proc.stderr
    shards = check_federation(d, resolved(d, stdin=proc.stdout), 5, "fmlirl/Gridworld-v0")
    assert shards[3] == shards[0] and shards[4] == shards[1]


@needs_compose
def test_generator_pendulum_with_learner_settings(d: Deploy) -> None:
    proc = generate(d, "3", "data/Pendulum-v1/*.npz", "--rounds", "4", "--set", "sac.batch_size=64")
    assert proc.returncode == 0, proc.stderr
    cfg = resolved(d, stdin=proc.stdout)
    shards = check_federation(d, cfg, 3, "Pendulum-v1")
    assert all(s.parent.name == "Pendulum-v1" for s in shards)
    settings = load_settings(ServerSettings, environ=cfg["services"]["server"]["environment"])
    assert settings.rounds == 4 and settings.sac.batch_size == 64
    assert settings.irl.env_steps == 500 and settings.sac.hidden == (64, 64)
    assert settings.run_dir == "/runs/Pendulum-v1-r4-t5"


@pytest.mark.parametrize(("args", "message"), [
    (["3", "data/nowhere/*.npz"], "no shard file matches"),
    (["0", GRIDWORLD_GLOB], "N must be >= 1"),
    (["3", GRIDWORLD_GLOB, "--set", "rounds=9"], "use the generator's own flag"),
    (["3", GRIDWORLD_GLOB, "--set", "novalue"], "expected KEY=VALUE"),
    (["3", GRIDWORLD_GLOB, "--min-clients", "4"], "between 1 and N=3"),
])
def test_generator_refuses_bad_arguments(d: Deploy, args: list[str], message: str) -> None:
    proc = generate(d, *args)
    assert proc.returncode == 2 and message in proc.stderr and proc.stdout == ""


# --- the Dockerfile ---------------------------------------------------------------------------

KNOWN_INSTRUCTIONS = {"FROM", "RUN", "CMD", "LABEL", "EXPOSE", "ENV", "ADD", "COPY", "ENTRYPOINT",
                      "VOLUME", "USER", "WORKDIR", "ARG", "ONBUILD", "STOPSIGNAL", "HEALTHCHECK",
                      "SHELL"}


def dockerfile_instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with continuation lines joined and comments dropped."""
    out: list[tuple[str, str]] = []
    pending = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if pending and line.startswith("#"):
            continue  # a comment inside a continued instruction
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        full = (pending + line).strip()
        pending = ""
        word, _, rest = full.partition(" ")
        out.append((word, rest.strip()))
    assert not pending, "the Dockerfile ends inside a continued line"
    return out


def stages(steps: list[tuple[str, str]]) -> list[list[tuple[str, str]]]:
    """The instructions of each build stage (a FROM starts one)."""
    out: list[list[tuple[str, str]]] = []
    for word, arg in steps:
        if word == "FROM":
            out.append([])
        out[-1].append((word, arg))
    return out


def test_dockerfile_instructions(d: Deploy) -> None:
    steps = dockerfile_instructions(d.dockerfile.read_text())
    words = [w for w, _ in steps]
    assert set(words) <= KNOWN_INSTRUCTIONS, f"unknown: {set(words) - KNOWN_INSTRUCTIONS}"
    assert all(w == w.upper() for w in words)
    args = [arg for w, arg in steps[: words.index("FROM")] if w == "ARG"]
    assert "BASE_IMAGE=python:3.11-slim" in args, "the base image is a build argument"
    froms = [arg for w, arg in steps if w == "FROM"]
    assert froms == ["${BASE_IMAGE} AS base", "base AS deps", "deps AS wheel", "base"]
    for word, arg in steps:
        if word in ("CMD", "ENTRYPOINT") or (word == "RUN" and arg.startswith("[")):
            assert isinstance(json.loads(arg), list), f"{word} {arg}: exec form must be JSON"
        if word == "ADD":
            assert not re.search(r"https?://", arg), "no ADD from a URL"
        if word == "COPY" and not arg.startswith("--from"):
            for src in arg.split()[:-1]:
                assert (d.root / src).exists(), f"COPY {src}: not in the repository"


def test_dockerfile_installs_torch_then_deps_then_the_code_from_a_wheelhouse_or_the_index(
        d: Deploy) -> None:
    steps = dockerfile_instructions(d.dockerfile.read_text())
    _, deps, wheel, image = stages(steps[[w for w, _ in steps].index("FROM"):])
    torch_arg = next(a for w, a in steps if w == "ARG" and a.startswith("TORCH="))
    pin = torch_arg.split("=", 1)[1]
    from packaging.requirements import Requirement

    torch_req = next(Requirement(r) for r in tomllib.loads((d.root / "pyproject.toml").read_text())
                     ["project"]["dependencies"] if r.startswith("torch"))
    assert torch_req.specifier.contains(pin.split("==")[1]), (pin, str(torch_req))
    # The deps stage sees only pyproject.toml and the wheelhouse: a code change never reaches it.
    copies = [a for w, a in deps if w == "COPY"]
    assert copies == ["deploy/wheelhouse/ /wheelhouse/", "pyproject.toml /tmp/pyproject.toml"]
    (run,) = [a for w, a in deps if w == "RUN"]
    assert "--no-index --find-links /wheelhouse" in run  # offline, from the wheelhouse ...
    assert "--index-url https://download.pytorch.org/whl/cpu" in run  # ... or torch's CPU index
    assert run.index('"$TORCH"') < run.rindex("-r /tmp/requirements.txt")
    assert ["COPY", ". /src"] in [list(s) for s in wheel]
    # Only the deps' virtual environment, the wheel and the probe reach the image.
    assert sorted(a for w, a in image if w == "COPY") == sorted([
        "--from=deps /opt/fmlirl /opt/fmlirl", "--from=wheel /dist /dist",
        "deploy/healthcheck.py /usr/local/bin/fml-healthcheck"])
    runs = [a for w, a in steps if w == "RUN"]
    assert not any("[dev]" in a or " -e " in a for a in runs), "no dev extras, no editable"
    assert (d.root / "deploy" / "wheelhouse" / "README.md").is_file()
    assert "deploy/wheelhouse/*" in (d.root / ".gitignore").read_text().split()


def test_dockerfile_runs_unprivileged_without_secrets(d: Deploy) -> None:
    steps = dockerfile_instructions(d.dockerfile.read_text())
    users = [(i, arg) for i, (w, arg) in enumerate(steps) if w == "USER"]
    assert users, "the image must switch to a non-root user"
    last_user_at, last_user = users[-1]
    assert last_user.split(":")[0] not in ("root", "0")
    workdirs = [arg for w, arg in steps if w == "WORKDIR"]
    assert workdirs[-1] == "/app"
    for i, (word, arg) in enumerate(steps):
        if word in ("ENV", "ARG"):
            names = re.findall(r"([A-Za-z_][A-Za-z0-9_]*)=", arg) or [arg.split()[0]]
            for name in names:
                assert not re.search(r"SECRET|TOKEN|PASSW|API_?KEY|CREDENTIAL", name, re.I), name
        if word in ("CMD", "ENTRYPOINT"):
            assert i > last_user_at
    entry = [arg for w, arg in steps if w == "ENTRYPOINT"]
    assert not entry or json.loads(entry[-1]) == [], "ENTRYPOINT must stay neutral (compose sets command)"
    assert "HEALTHCHECK" not in {w for w, _ in steps}, "the clients share the image: probe in compose"


def test_dockerignore_keeps_secrets_runs_and_benchmark_data_out_of_the_context(d: Deploy) -> None:
    import fnmatch

    patterns = [ln.strip() for ln in d.dockerignore.read_text().splitlines()
                if ln.strip() and not ln.startswith("#")]
    assert not any(p.startswith("!") for p in patterns), "a deny-list: it names no package"

    def excluded(path: str) -> bool:
        parts = path.split("/")
        prefixes = ["/".join(parts[: k + 1]) for k in range(len(parts))]
        return any(fnmatch.fnmatch(pre, pat.removeprefix("**/")) or fnmatch.fnmatch(pre, pat)
                   or fnmatch.fnmatch(parts[-1], pat.removeprefix("**/"))
                   for pat in patterns for pre in prefixes)

    for private in (".git", ".venv", ".env", "runs/x/state.json", "build/lib", "deploy/secrets/ca.key",
                    "secrets/server/server.key", "x/client.pem", "site0/token", "server/clients.toml",
                    "data/paper/Hopper-v5/level1_1.00.npz", "data/Pendulum-v1/checkpoints/a.safetensors",
                    "docs/results/cpu/cells/x.json", "results/cpu/cells/x.json", "tests/conftest.py"):
        assert excluded(private), f"{private} reaches the build context"
    for needed in ("pyproject.toml", "README.md", "src/fmlirl/__init__.py", "server/coordinator.py",
                   "data/fmlirl/Gridworld-v0/0_expert.npz", "deploy/healthcheck.py"):
        assert not excluded(needed), f"{needed} is needed by the build"


# --- the health probe, against a real fml-server ----------------------------------------------

@pytest.mark.multiprocess
def test_health_probe_against_a_live_server(d: Deploy, tmp_path: Path) -> None:
    """The compose healthcheck as configured: the server's own directory, mutual TLS."""
    from fmlirl.common.credentials import init_deployment

    fml_server = Path(sys.executable).parent / "fml-server"
    if not fml_server.exists():
        pytest.skip(f"{fml_server} is not installed")
    run_dir = tmp_path / "run"
    creds = tmp_path / "secrets"
    init_deployment(creds, ["client0"], ["server", "localhost", "127.0.0.1"])
    env = {k: v for k, v in _clean_env().items() if not k.startswith("FMLIRL_")}
    env.update(FMLIRL_PORT="0", FMLIRL_MIN_CLIENTS="3", FMLIRL_RUN_DIR=str(run_dir),
               FMLIRL_CREDENTIALS_DIR=str(creds / "server"))
    server = subprocess.Popen([str(fml_server)], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while not (run_dir / "port").exists():
            assert server.poll() is None, server.stderr.read() if server.stderr else ""
            assert time.monotonic() < deadline, "fml-server did not start"
            time.sleep(0.1)
        target = f"127.0.0.1:{int((run_dir / 'port').read_text())}"
        ok = subprocess.run([sys.executable, str(d.probe), target, "--credentials", str(creds / "server")],
                            capture_output=True, text=True, timeout=30)
        assert ok.returncode == 0 and "SERVING" in ok.stdout, ok.stderr
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(30)
    down = subprocess.run([sys.executable, str(d.probe), target, "--timeout", "1"],
                          capture_output=True, text=True, timeout=30)
    assert down.returncode == 1 and "UNAVAILABLE" in down.stderr


# --- the Kubernetes manifests -----------------------------------------------------------------

K8S_VERSIONS = ("1.30.0", "1.37.0")  # the oldest supported minor we aim at, and the newest schema


def k8s_docs(text: str) -> list[dict[str, Any]]:
    import yaml  # kubernetes-validate's dependency (dev extra)

    return [doc for doc in yaml.safe_load_all(text) if doc is not None]


def test_committed_k8s_manifests_are_the_generator_output(d: Deploy) -> None:
    proc = generate(d, "3", GRIDWORLD_GLOB, "--format", "k8s")
    assert proc.returncode == 0, proc.stderr
    committed = d.root / "deploy" / "k8s" / "fmlirl.yaml"
    assert proc.stdout == committed.read_text(), (
        f"deploy/k8s/fmlirl.yaml is stale: python deploy/make_compose.py 3 '{GRIDWORLD_GLOB}' "
        "--format k8s > deploy/k8s/fmlirl.yaml")


@pytest.mark.parametrize("n", [3, 5])
def test_k8s_manifests_validate_against_the_kubernetes_schemas(d: Deploy, n: int) -> None:
    import kubernetes_validate

    proc = generate(d, str(n), GRIDWORLD_GLOB, "--format", "k8s")
    assert proc.returncode == 0, proc.stderr
    docs = k8s_docs(proc.stdout)
    for version in K8S_VERSIONS:
        for doc in docs:
            kubernetes_validate.validate(doc, version, strict=True)  # raises on any error
    kinds = [(doc["kind"], doc["metadata"]["name"]) for doc in docs]
    assert ("Deployment", "fmlirl-server") in kinds and ("Service", "fmlirl-server") in kinds
    assert ("PersistentVolumeClaim", "fmlirl-runs") in kinds
    jobs = [doc for doc in docs if doc["kind"] == "Job"]
    assert [j["metadata"]["name"] for j in jobs] == [f"fmlirl-client{i}" for i in range(n)]
    bad = {**docs[0], "spec": {**docs[0]["spec"], "accesModes": ["ReadWriteOnce"]}}
    with pytest.raises(kubernetes_validate.ValidationError):  # the check is not vacuous
        kubernetes_validate.validate(bad, K8S_VERSIONS[0], strict=True)


def test_k8s_pods_are_unprivileged_probed_and_get_their_data_from_volumes(d: Deploy) -> None:
    docs = k8s_docs((d.root / "deploy" / "k8s" / "fmlirl.yaml").read_text())
    pods = [doc["spec"]["template"]["spec"] for doc in docs if doc["kind"] in ("Deployment", "Job")]
    assert len(pods) == 4
    for pod in pods:
        assert pod["securityContext"]["runAsNonRoot"] and pod["securityContext"]["runAsUser"] == 10001
        (c,) = pod["containers"]
        sec = c["securityContext"]
        assert sec["readOnlyRootFilesystem"] and not sec["allowPrivilegeEscalation"]
        assert sec["capabilities"]["drop"] == ["ALL"] and "requests" in c["resources"]
        mounts = {m["mountPath"]: m for m in c["volumeMounts"]}
        assert mounts["/secrets"]["readOnly"] and "/tmp" in mounts
        secrets = [v for v in pod["volumes"] if "secret" in v]
        assert len(secrets) == 1, "credentials come from a Secret"
    server = next(doc for doc in docs if doc["kind"] == "Deployment")
    assert server["spec"]["replicas"] == 1 and server["spec"]["strategy"]["type"] == "Recreate"
    (c,) = server["spec"]["template"]["spec"]["containers"]
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert c[probe]["exec"]["command"][0] == "fml-healthcheck", probe  # gRPC health, mTLS
    env = {e["name"]: e["value"] for e in c["env"]}
    settings = load_settings(ServerSettings, environ={k: v for k, v in env.items()
                                                      if k.startswith("FMLIRL_")})
    assert settings.min_clients == 3 and settings.run_dir.startswith("/runs/")
    for i, job in enumerate(doc for doc in docs if doc["kind"] == "Job"):
        pod = job["spec"]["template"]["spec"]
        assert pod["nodeSelector"] == {"fmlirl/site": f"client{i}"}
        args = pod["containers"][0]["command"]
        assert args[args.index("--server") + 1] == "fmlirl-server:50051"
        assert args[args.index("--data") + 1] == "/data/shard.npz"
        shard = next(v for v in pod["volumes"] if v["name"] == "shard")
        assert shard["persistentVolumeClaim"] == {"claimName": f"fmlirl-client{i}-shard",
                                                  "readOnly": True}
