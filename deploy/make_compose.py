#!/usr/bin/env python3
"""Write a compose file (or, with ``--format k8s``, Kubernetes manifests) for one fml-server and
N fml-client containers, to stdout.

The deployment is the secure one (docs/security.md): a one-shot ``credentials`` service runs
``fml credentials init`` into ./deploy/secrets on the host (only what is missing: restarts keep
the certificates and tokens), the server talks mutual TLS and checks every call against the
client registry, and each container mounts only its own credentials directory, read-only.

    python deploy/make_compose.py N SHARD_GLOB [--env ENV] [--rounds M] [--local-steps T]
                                  [--min-clients K] [--set KEY=VALUE ...] > docker-compose.N.yml
    python deploy/make_compose.py N SHARD_GLOB --format k8s ... > deploy/k8s/fmlirl.yaml

Kubernetes (``deploy/k8s/README.md``): the server as a Deployment (one replica, recreated, never
two) with a PersistentVolumeClaim for its run directory and a Service, probed by the gRPC health
check over mutual TLS; client site i as a Job pinned to nodes labelled ``fmlirl/site=clientI``,
its shard from the PersistentVolumeClaim ``fmlirl-clientI-shard``, its credentials from the
Secret ``fmlirl-clientI-credentials``; every pod non-root with a read-only root filesystem.

Run it from anywhere; write the file into the repository root (next to docker-compose.yml): the
build context and the shard paths in it are relative to the repository root. SHARD_GLOB is
matched relative to the repository root (or absolute), sorted; client i mounts shard i, read-only,
at /data/shard.npz and nothing else. With fewer shards than clients the shards are reused in
turn (a note on stderr): fine for a load test, but such clients hold the same expert.

ENV defaults to the shards' directory under data/ (data/<env id>/*.npz). Every setting not given
comes from the server's preset (``cpu`` by default: ``fmlirl.irl.presets``, per task); the
generator writes the preset's rounds and local steps into the file, overridable at ``docker
compose up`` time through FML_ROUNDS / FML_LOCAL_STEPS (they name the run directory), and
``--set sac.batch_size=64`` adds FMLIRL_SAC__BATCH_SIZE=64 to the server. The committed
docker-compose.yml is exactly ``make_compose.py 3 'data/fmlirl/Gridworld-v0/*.npz'`` (a test
checks it).

It needs the fmlirl package (for the presets), nothing else: the YAML is written by hand, every
string JSON-quoted.
"""

from __future__ import annotations

import argparse
import glob
import json
import re
import shlex
import sys
from pathlib import Path

from fmlirl.irl.presets import DEFAULT_PRESET, preset_values

ROOT = Path(__file__).resolve().parent.parent
PORT = 50051
IMAGE = "fmlirl:latest"
SECRETS = "./deploy/secrets"
"""Host directory of the deployment's credentials (git-ignored; outside the build context)."""
APP_UID = 10001
"""The image's non-root user (deploy/Dockerfile), owner of the credentials files."""

# Set by the generator itself; --set may not override them.
RESERVED = {"host", "port", "env", "rounds", "local_steps", "min_clients", "run_dir"}


def q(text: str) -> str:
    """A YAML double-quoted scalar (JSON strings are valid YAML)."""
    return json.dumps(text)


def env_var(key: str) -> str:
    """``sac.batch_size`` -> ``FMLIRL_SAC__BATCH_SIZE`` (see common/config.py)."""
    return "FMLIRL_" + key.replace(".", "__").replace("-", "_").upper()


def infer_env(shards: list[Path]) -> str | None:
    """``<root>/data/<env id>/x.npz`` -> env id, when every shard agrees."""
    ids = set()
    for s in shards:
        try:
            rel = s.parent.relative_to(ROOT / "data")
        except ValueError:
            return None
        ids.add(rel.as_posix())
    return ids.pop() if len(ids) == 1 and "." not in ids else None


def shown(path: Path) -> str:
    """A path as the compose file writes it: ./relative to the repository root, else absolute."""
    try:
        return "./" + path.relative_to(ROOT).as_posix()
    except ValueError:
        return path.as_posix()


def run_name(env_id: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", env_id)


def render(n: int, shards: list[Path], env_id: str, rounds: int, local_steps: int,
           min_clients: int, settings: dict[str, str], argv: list[str]) -> str:
    # One service builds the image (the first to start: every other one depends on it), the
    # others run it: one build context sent, not five.
    build = ["    build:", "      context: .", "      dockerfile: deploy/Dockerfile",
             f"    image: {q(IMAGE)}", "    init: true"]
    image = [f"    image: {q(IMAGE)}", "    init: true"]
    env = {
        "FMLIRL_HOST": "0.0.0.0",
        "FMLIRL_PORT": str(PORT),
        "FMLIRL_ENV": env_id,
        "FMLIRL_ROUNDS": f"${{FML_ROUNDS:-{rounds}}}",
        "FMLIRL_LOCAL_STEPS": f"${{FML_LOCAL_STEPS:-{local_steps}}}",
        "FMLIRL_MIN_CLIENTS": str(min_clients),
        "FMLIRL_CREDENTIALS_DIR": "/secrets",
        # One directory per task, rounds and local steps: a restart with the same settings
        # resumes from its checkpoint, other settings start a fresh run beside it.
        "FMLIRL_RUN_DIR": f"/runs/{run_name(env_id)}-r${{FML_ROUNDS:-{rounds}}}"
                          f"-t${{FML_LOCAL_STEPS:-{local_steps}}}",
        **{env_var(k): v for k, v in sorted(settings.items())},
    }
    lines = [
        "# Generated by deploy/make_compose.py; regenerate rather than edit:",
        "#   python deploy/make_compose.py " + shlex.join(argv),
        "# Run from the repository root: docker compose up --build   (or: docker-compose up --build)",
        "# Results: the named volume `runs`, directory FMLIRL_RUN_DIR below (deploy/README.md).",
        'version: "3.8"',
        "",
        "services:",
        "  credentials:",
        *build,
        "    command: [" + ", ".join(q(c) for c in [
            "fml", "credentials", "init", "--out", "/secrets", "--clients",
            ",".join(f"client{i}" for i in range(n)), "--server-names", "server,localhost,127.0.0.1",
            "--owner", f"{APP_UID}:{APP_UID}"]) + "]",
        '    user: "0:0"',
        "    volumes:",
        f"      - {q(SECRETS + ':/secrets')}",
        '    restart: "no"',
        "  server:",
        *image,
        '    command: ["fml-server"]',
        "    environment:",
        *(f"      {k}: {q(v)}" for k, v in env.items()),
        "    volumes:",
        f"      - {q('runs:/runs')}",
        f"      - {q(SECRETS + '/server:/secrets:ro')}",
        "    depends_on:",
        "      credentials:",
        "        condition: service_completed_successfully",
        "    healthcheck:",
        f'      test: ["CMD", "fml-healthcheck", {q(f"127.0.0.1:{PORT}")}, "--credentials", "/secrets"]',
        "      interval: 5s",
        "      timeout: 5s",
        "      retries: 12",
        "      start_period: 30s",
        '    restart: "on-failure:5"',
    ]
    for i in range(n):
        name = f"client{i}"
        command = ["fml-client", "--data", "/data/shard.npz", "--server", f"server:{PORT}",
                   "--client-id", name, "--index", str(i), "--credentials", "/secrets"]
        lines += [
            f"  {name}:",
            *image,
            "    command: [" + ", ".join(q(c) for c in command) + "]",
            "    volumes:",
            f"      - {q(shown(shards[i % len(shards)]) + ':/data/shard.npz:ro')}",
            f"      - {q(f'{SECRETS}/{name}:/secrets:ro')}",
            "    depends_on:",
            "      server:",
            "        condition: service_healthy",
            '    restart: "on-failure:5"',
        ]
    lines += ["", "volumes:", "  runs: {}", ""]
    return "\n".join(lines)


def yaml_lines(value: object, indent: int = 0) -> list[str]:
    """A JSON-like value as block YAML (mappings, sequences; scalars JSON-quoted, which YAML
    reads as the same value)."""
    pad = " " * indent
    if isinstance(value, dict):
        out = []
        for k, v in value.items():
            if isinstance(v, (dict, list)) and v:
                out += [f"{pad}{k}:", *yaml_lines(v, indent + 2)]
            else:
                out.append(f"{pad}{k}: {json.dumps(v)}")
        return out
    if isinstance(value, list):
        out = []
        for item in value:
            sub = yaml_lines(item, indent + 2)
            out.append(f"{pad}- {sub[0].lstrip()}" if sub else f"{pad}- {json.dumps(item)}")
            out += sub[1:]
        return out
    return [f"{pad}{json.dumps(value)}"]


def _pod_security() -> dict[str, object]:
    return {"runAsNonRoot": True, "runAsUser": APP_UID, "runAsGroup": APP_UID, "fsGroup": APP_UID,
            "seccompProfile": {"type": "RuntimeDefault"}}


def _container_security() -> dict[str, object]:
    return {"readOnlyRootFilesystem": True, "allowPrivilegeEscalation": False,
            "capabilities": {"drop": ["ALL"]}}


def _tmp_volume() -> tuple[dict[str, object], dict[str, object]]:
    """A writable /tmp (the root filesystem is read-only) and the working directory there."""
    return {"name": "tmp", "emptyDir": {}}, {"name": "tmp", "mountPath": "/tmp"}


def render_k8s(n: int, env_id: str, rounds: int, local_steps: int, min_clients: int,
               settings: dict[str, str], argv: list[str]) -> str:
    """The Kubernetes manifests of the same run (multi-document YAML)."""
    labels = {"app.kubernetes.io/name": "fmlirl", "app.kubernetes.io/component": "server"}
    run_dir = f"/runs/{run_name(env_id)}-r{rounds}-t{local_steps}"
    env = {"FMLIRL_HOST": "0.0.0.0", "FMLIRL_PORT": str(PORT), "FMLIRL_ENV": env_id,
           "FMLIRL_ROUNDS": str(rounds), "FMLIRL_LOCAL_STEPS": str(local_steps),
           "FMLIRL_MIN_CLIENTS": str(min_clients), "FMLIRL_CREDENTIALS_DIR": "/secrets",
           "FMLIRL_RUN_DIR": run_dir, "MPLCONFIGDIR": "/tmp",
           **{env_var(k): v for k, v in sorted(settings.items())}}
    probe = {"exec": {"command": ["fml-healthcheck", f"127.0.0.1:{PORT}", "--credentials", "/secrets"]},
             "periodSeconds": 10, "timeoutSeconds": 5}
    tmp_volume, tmp_mount = _tmp_volume()
    docs: list[dict[str, object]] = [
        {"apiVersion": "v1", "kind": "PersistentVolumeClaim",
         "metadata": {"name": "fmlirl-runs", "labels": labels},
         "spec": {"accessModes": ["ReadWriteOnce"], "resources": {"requests": {"storage": "1Gi"}}}},
        {"apiVersion": "v1", "kind": "Service", "metadata": {"name": "fmlirl-server", "labels": labels},
         "spec": {"selector": labels, "ports": [{"name": "grpc", "port": PORT, "targetPort": PORT,
                                                 "protocol": "TCP"}]}},
        {"apiVersion": "apps/v1", "kind": "Deployment",
         "metadata": {"name": "fmlirl-server", "labels": labels},
         "spec": {"replicas": 1, "strategy": {"type": "Recreate"},  # one writer of the run dir
                  "selector": {"matchLabels": labels},
                  "template": {"metadata": {"labels": labels}, "spec": {
                      "securityContext": _pod_security(),
                      "containers": [{
                          "name": "server", "image": IMAGE, "imagePullPolicy": "IfNotPresent",
                          "command": ["fml-server"], "workingDir": "/tmp",
                          "env": [{"name": k, "value": v} for k, v in env.items()],
                          "ports": [{"name": "grpc", "containerPort": PORT}],
                          "startupProbe": {**probe, "failureThreshold": 30},
                          "readinessProbe": probe, "livenessProbe": {**probe, "failureThreshold": 6},
                          "resources": {"requests": {"cpu": "500m", "memory": "1Gi"},
                                        "limits": {"memory": "4Gi"}},
                          "securityContext": _container_security(),
                          "volumeMounts": [{"name": "runs", "mountPath": "/runs"},
                                           {"name": "credentials", "mountPath": "/secrets",
                                            "readOnly": True}, tmp_mount]}],
                      "volumes": [{"name": "runs", "persistentVolumeClaim": {"claimName": "fmlirl-runs"}},
                                  {"name": "credentials", "secret": {
                                      "secretName": "fmlirl-server-credentials", "defaultMode": 0o440}},
                                  tmp_volume]}}}},
    ]
    for i in range(n):
        name = f"client{i}"
        site = {"app.kubernetes.io/name": "fmlirl", "app.kubernetes.io/component": "client",
                "fmlirl/site": name}
        docs += [
            {"apiVersion": "v1", "kind": "PersistentVolumeClaim",
             "metadata": {"name": f"fmlirl-{name}-shard", "labels": site},
             "spec": {"accessModes": ["ReadWriteOnce"], "resources": {"requests": {"storage": "1Gi"}}}},
            {"apiVersion": "batch/v1", "kind": "Job", "metadata": {"name": f"fmlirl-{name}", "labels": site},
             "spec": {"backoffLimit": 5, "template": {"metadata": {"labels": site}, "spec": {
                 "restartPolicy": "OnFailure", "nodeSelector": {"fmlirl/site": name},
                 "securityContext": _pod_security(),
                 "containers": [{
                     "name": "client", "image": IMAGE, "imagePullPolicy": "IfNotPresent",
                     "command": ["fml-client", "--data", "/data/shard.npz", "--server",
                                 f"fmlirl-server:{PORT}", "--client-id", name, "--index", str(i),
                                 "--credentials", "/secrets"],
                     "workingDir": "/tmp", "env": [{"name": "MPLCONFIGDIR", "value": "/tmp"}],
                     "resources": {"requests": {"cpu": "1", "memory": "2Gi"},
                                   "limits": {"memory": "4Gi"}},
                     "securityContext": _container_security(),
                     "volumeMounts": [{"name": "shard", "mountPath": "/data", "readOnly": True},
                                      {"name": "credentials", "mountPath": "/secrets", "readOnly": True},
                                      tmp_mount]}],
                 "volumes": [{"name": "shard", "persistentVolumeClaim": {
                                 "claimName": f"fmlirl-{name}-shard", "readOnly": True}},
                             {"name": "credentials", "secret": {
                                 "secretName": f"fmlirl-{name}-credentials", "defaultMode": 0o440}},
                             tmp_volume]}}}},
        ]
    head = ["# Generated by deploy/make_compose.py; regenerate rather than edit:",
            "#   python deploy/make_compose.py " + shlex.join(argv),
            "# How to apply it to a cluster: deploy/k8s/README.md (no cluster runs it here)."]
    body: list[str] = []
    for doc in docs:
        body += ["---", *yaml_lines(doc)]
    return "\n".join([*head, *body, ""])


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog="make_compose.py", description=__doc__.splitlines()[0])
    p.add_argument("n", type=int, help="number of clients")
    p.add_argument("shards", help="glob of shard files, relative to the repository root")
    p.add_argument("--env", help="environment id (default: from data/<env id>/)")
    p.add_argument("--rounds", type=int, help="communication rounds (default per task)")
    p.add_argument("--local-steps", type=int, help="local steps T (default per task)")
    p.add_argument("--min-clients", type=int, help="clients needed before a round opens (default N)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="extra server setting, e.g. sac.batch_size=64 (repeatable)")
    p.add_argument("--format", choices=("compose", "k8s"), default="compose",
                   help="a compose file (default) or Kubernetes manifests")
    args = p.parse_args(argv)

    def fail(msg: str) -> int:
        print(f"make_compose.py: error: {msg}", file=sys.stderr)
        return 2

    if args.n < 1:
        return fail("N must be >= 1")
    pattern = args.shards if Path(args.shards).is_absolute() else str(ROOT / args.shards)
    shards = sorted(Path(s).resolve() for s in glob.glob(pattern) if Path(s).is_file())
    if not shards:
        return fail(f"no shard file matches {args.shards!r} (relative to {ROOT})")
    env_id = args.env or infer_env(shards)
    if env_id is None:
        return fail("cannot tell the environment from the shard paths: give --env")
    preset = preset_values(DEFAULT_PRESET, env_id)  # what the server will fill in
    settings: dict[str, str] = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key:
            return fail(f"--set {item!r}: expected KEY=VALUE")
        if key in RESERVED:
            return fail(f"--set {key}: use the generator's own flag for it")
        settings[key] = value
    rounds = args.rounds or int(preset.get("rounds", 40))
    local_steps = args.local_steps or int(preset.get("local_steps", 5))
    min_clients = args.min_clients or args.n
    if not 1 <= min_clients <= args.n:
        return fail(f"--min-clients must be between 1 and N={args.n}")
    if args.n > len(shards):
        print(f"make_compose.py: note: {len(shards)} shards for {args.n} clients: client i mounts "
              f"shard i mod {len(shards)}", file=sys.stderr)
    if args.format == "k8s":
        sys.stdout.write(render_k8s(args.n, env_id, rounds, local_steps, min_clients, settings, argv))
    else:
        sys.stdout.write(render(args.n, shards, env_id, rounds, local_steps, min_clients, settings,
                                argv))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
