"""``fml-server``: serve one federated run until it is finished, resuming from RUN_DIR if present.

    fml-server --credentials-dir DIR/server [--config run.toml] [--port 0] [--env ENV]
               [--preset cpu|paper|none] [--rounds M] [--local-steps T]
               [--aggregate dual|q_only|reward_only|none] [--min-clients N] [--run-dir DIR]
               [--sac.* / --irl.* / --finite.* learner settings, as in fml simulate]

Transport and admission (docs/security.md): TLS with the certificate in ``--credentials-dir``
(or ``--tls-cert``/``--tls-key``), mutual TLS when a client CA is there (``ca.pem`` or
``--tls-client-ca``), and every call checked against the client registry (``clients.toml`` or
``--clients-file``). ``fml credentials init --out DIR --clients a,b,c`` makes all of it.
Plaintext only with ``--insecure`` (a warning is logged; with ``--clients-file`` the tokens are
still checked, but travel in the clear).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from fmlirl.common.config import ConfigError, add_flags, load_settings
from fmlirl.common.logs import configure_logging, get_logger
from fmlirl.common.signals import exit_status, stop_on_sigterm, stopped_by
from fmlirl.irl.presets import LEARNER_SECTIONS, epilog, preset_paths
from fmlirl.server.settings import ServerSettings

LINGER_S = 1.0
"""How long the finished server keeps answering (so clients learn that the run is over)."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fml-server", description="F-ML-IRL federation server",
                                     epilog=epilog(), formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", help="TOML file with the same keys as the flags")
    add_flags(parser, ServerSettings, preset_paths=preset_paths(), advanced=LEARNER_SECTIONS)
    return parser


def serve(settings: ServerSettings) -> int:
    """Run the federation; returns the exit status."""
    # reason: torch, grpc and the learners load only to serve, not for --help or a bad flag
    import torch

    from fmlirl.common.aggregation import AggregateMode
    from fmlirl.common.files import write_atomic
    from fmlirl.irl.factory import space_spec
    from fmlirl.server.auth import resolve_security
    from fmlirl.server.coordinator import Coordinator
    from fmlirl.server.service import start_server

    torch.set_num_threads(settings.threads)
    if settings.aggregate is AggregateMode.CENTRALIZED:
        raise ConfigError("aggregate=centralized is not a federation (one learner on all shards "
                          "pooled); use `fml simulate --aggregate centralized`")
    log = get_logger("fmlirl.server")
    security = resolve_security(settings)
    if security.insecure:
        log.warning("plaintext gRPC: anyone on the network can read and alter the models"
                    + ("" if security.registry_path else ", and no client is authenticated"),
                    insecure=True)
    try:
        coordinator = Coordinator(settings, space_spec(settings.env))
    except ValueError as e:
        raise ConfigError(str(e)) from None
    if coordinator.state.finished:
        print(f"fml-server: the run in {settings.run_dir} is already finished")
        return 0
    sink = None
    if settings.tensorboard_dir:
        from fmlirl.common.tensorboard import TensorBoardSink  # reason: the tensorboard extra

        sink = TensorBoardSink(settings.tensorboard_dir)
        coordinator.row_listeners.append(sink)
    server, port = start_server(coordinator, settings.learner_json(), settings.host, settings.port,
                                security=security)
    ops = None
    try:
        run_dir = Path(settings.run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        if settings.metrics_port >= 0:
            from fmlirl.server.ops import OpsServer  # reason: prometheus-client, only with a port

            ops = OpsServer(coordinator.ops_view, server.service.calls,
                            settings.metrics_host, settings.metrics_port)
            write_atomic(run_dir / "metrics_port", f"{ops.port}\n")
            log.info("operators' view", url=f"http://{settings.metrics_host}:{ops.port}/")
        write_atomic(run_dir / "port", f"{port}\n")
        print(f"fml-server: listening on {settings.host}:{port} ({security.describe()})", flush=True)
        log.info("listening", host=settings.host, port=port, security=security.describe(),
                 resumed_after=coordinator.state.round_done)
        try:
            summary = coordinator.run()
        except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM (common/signals.py)
            print(f"fml-server: {stopped_by(e)} after round {coordinator.state.round_done}; its "
                  f"checkpoint is in {run_dir}: the same command resumes the run", file=sys.stderr)
            return exit_status(e)
        finally:
            write_final_views(coordinator, run_dir)
        time.sleep(LINGER_S)
        print(json.dumps({k: summary[k] for k in ("true_return_mean", "true_return_per_client",
                                                  "random_return", "wall_seconds")} if summary
                         else {}, indent=2))
    finally:
        server.stop(grace=1.0).wait(5)
        if ops is not None:
            ops.stop()
        if sink is not None:
            sink.close()
    return 0


def write_final_views(coordinator: Any, run_dir: Path) -> None:
    """What an operator looks at after the server is gone: the status page as it last was
    (``status.html``) and the learning curve (``convergence.png``); a failure is logged, never
    raised (the checkpoint is what matters)."""
    from fmlirl.common.files import write_atomic
    from fmlirl.common.plots import convergence_plot  # reason: matplotlib, only at the end
    from fmlirl.server.ops import status_page
    from fmlirl.server.report import summary_of

    log = get_logger("fmlirl.server")
    try:
        view = coordinator.ops_view()
        write_atomic(run_dir / "status.html", status_page(view))
        if any("true_return_mean" in h for h in coordinator.state.history):
            summary = summary_of(coordinator.settings, coordinator.state)
            if summary["random_return"] is None:  # the clients' last reports have not come
                summary["random_return"] = float("nan")
            convergence_plot(coordinator.state.history, summary, run_dir / "convergence.png")
    except Exception as e:  # reason: a view must not turn a finished run into a failed one
        log.warning("final status page or plot not written", error=str(e)[:200])


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    stop_on_sigterm()  # docker stop / Kubernetes: the final views, as on Ctrl-C
    try:
        settings = load_settings(ServerSettings, args, args.config)
        configure_logging(settings.log_level)
        return serve(settings)
    except KeyboardInterrupt as e:  # before the coordinator was up: nothing to resume
        print(f"fml-server: {stopped_by(e)}", file=sys.stderr)
        return exit_status(e)
    except (ConfigError, OSError) as e:
        print(f"fml-server: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
