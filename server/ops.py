"""The operators' view of a running server: Prometheus metrics, a JSON status and a status page.

    fml-server ... --metrics-port 9100 [--metrics-host 127.0.0.1]

One small HTTP server on a port of its own (off by default), read-only, bound to loopback
unless ``metrics_host`` says otherwise, answering:

- ``/metrics``: the Prometheus text format (``prometheus-client``), from one
  :meth:`~fmlirl.server.coordinator.Coordinator.ops_view` snapshot per scrape;
- ``/status.json``: that snapshot;
- ``/``: a status page made from it (sites, round progress, the learning curve as inline SVG;
  no script, refreshed by the browser every few seconds).

What it shows is what the server already knows and logs: the roster's client ids and states,
round numbers, counts and bytes, and the evaluated true returns; never a model, a client's
metrics or anything of a demonstration. It shares no lock with the gRPC service beyond the
coordinator's (held only to copy the snapshot).
"""

from __future__ import annotations

import html
import threading
from collections.abc import Callable, Iterator, Mapping
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from fmlirl.common.files import finite_json
from fmlirl.common.logs import get_logger

SITE_STATES = ("waiting", "training", "pushed", "silent", "left", "offline")
"""Every state a site can be in (each is exported, zero or not)."""
REFRESH_S = 5
log = get_logger("fmlirl.server.ops")

View = Callable[[], dict[str, Any]]
Calls = Callable[[], Mapping[tuple[str, str], int]]
"""Calls by (method, status code), "OK" for those answered."""


def _sum_groups(history: list[dict[str, Any]], key: str) -> dict[str, int]:
    out: dict[str, int] = {}
    for row in history:
        for g, b in (row.get(key) or {}).items():
            out[g] = out.get(g, 0) + int(b)
    return out


class FederationCollector(Collector):
    """Prometheus metrics of one snapshot of the coordinator (a collector: computed at scrape)."""

    def __init__(self, view: View, calls: Calls) -> None:
        self.view, self.calls = view, calls

    def collect(self) -> Iterator[Metric]:
        v = self.view()
        rnd = v["round"]
        yield GaugeMetricFamily("fmlirl_round_open", "the round open now (0: none)",
                                value=rnd["number"] if rnd else 0)
        yield CounterMetricFamily("fmlirl_rounds_completed", "rounds completed",
                                  value=v["rounds_done"])
        yield GaugeMetricFamily("fmlirl_rounds_planned", "rounds M of the run",
                                value=v["run"]["rounds"])
        yield GaugeMetricFamily("fmlirl_run_finished", "1 once the run is finished",
                                value=1 if v["finished"] else 0)
        yield GaugeMetricFamily("fmlirl_clients_joined", "clients of the run's roster",
                                value=len(v["sites"]))
        states = GaugeMetricFamily("fmlirl_clients", "clients by state", labels=["state"])
        for st in SITE_STATES:
            states.add_metric([st], sum(1 for s in v["sites"] if s["state"] == st))
        yield states
        yield GaugeMetricFamily("fmlirl_round_selected", "clients selected for the open round",
                                value=len(rnd["selected"]) if rnd else 0)
        yield GaugeMetricFamily("fmlirl_round_arrived", "updates counted in the open round",
                                value=len(rnd["arrived"]) if rnd else 0)
        yield CounterMetricFamily("fmlirl_updates_accepted", "updates counted (this process)",
                                  value=v["updates_accepted"])
        calls = sorted(self.calls().items())
        every = CounterMetricFamily("fmlirl_requests", "calls, by method and status code (OK: "
                                    "answered; this process)", labels=["method", "code"])
        refused = CounterMetricFamily("fmlirl_requests_refused", "calls refused, by method and "
                                      "status code (this process)", labels=["method", "code"])
        for (method, code), n in calls:
            every.add_metric([method, code], n)
            if code != "OK":
                refused.add_metric([method, code], n)
        yield every
        yield refused
        history = v["history"]
        moved = CounterMetricFamily("fmlirl_bytes", "bytes of each group in completed rounds: "
                                    "encoded groups and their share of the messages on the wire",
                                    labels=["group", "direction", "kind"])
        for direction in ("in", "out"):
            for kind, key in (("encoded", f"bytes_{direction}"), ("wire", f"wire_bytes_{direction}")):
                for g, b in sorted(_sum_groups(history, key).items()):
                    moved.add_metric([g, direction, kind], b)
        yield moved
        timed = [r for r in history if "round_seconds" in r]
        if timed:
            yield GaugeMetricFamily("fmlirl_round_wall_seconds", "wall time of the last "
                                    "completed round", value=timed[-1]["round_seconds"])
        evaluated = [r for r in history if "true_return_mean" in r]
        if evaluated:
            yield GaugeMetricFamily("fmlirl_true_return", "true return of the global model, "
                                    "mean over the clients that evaluated it (last evaluation)",
                                    value=evaluated[-1]["true_return_mean"])
            yield GaugeMetricFamily("fmlirl_true_return_round", "the round of that evaluation",
                                    value=evaluated[-1]["round"])
        spent = v["run"].get("privacy") or {}
        if "privacy_epsilon" in spent:
            yield GaugeMetricFamily("fmlirl_privacy_epsilon", "differential privacy: epsilon "
                                    "spent per client so far (at privacy_delta)",
                                    value=spent["privacy_epsilon"])


# ---------------------------------------------------------------------------------------------
# The status page.

def _curve_svg(history: list[dict[str, Any]], experts: list[float], width: int = 560,
               height: int = 220) -> str:
    pts = [(r["round"], r["true_return_mean"]) for r in history if "true_return_mean" in r]
    if not pts:
        return "<p class='muted'>No evaluation yet.</p>"
    xs = [p[0] for p in pts]
    ys = [p[1] for p in pts] + experts
    x0, x1 = min(xs), max(max(xs), min(xs) + 1)
    y0, y1 = min(ys), max(ys)
    if y1 / 2 - y0 / 2 < 5e-10:
        y0, y1 = y0 - 1, y1 + 1
    half = y1 / 2 - y0 / 2  # half the range: finite for any finite values (the range may not be)
    pad = 40

    def sx(x: float) -> float:
        return pad + (x - x0) / (x1 - x0) * (width - 2 * pad)

    def sy(y: float) -> float:
        frac = (y / 2 - y0 / 2) / half if half > 0 else 0.5
        return height - pad + frac * (2 * pad - height)

    line = " ".join(f"{sx(x):.1f},{sy(y):.1f}" for x, y in pts)
    parts = [f"<svg id='curve' width='{width}' height='{height}' role='img' "
             f"aria-label='true return per round'>",
             f"<rect x='{pad}' y='{pad / 2}' width='{width - 2 * pad}' "
             f"height='{height - 1.5 * pad}' fill='#fafafa' stroke='#ccc'/>"]
    for e in experts:
        parts.append(f"<line x1='{pad}' x2='{width - pad}' y1='{sy(e):.1f}' y2='{sy(e):.1f}' "
                     "stroke='#999' stroke-dasharray='4 3'/>")
    parts.append(f"<polyline points='{line}' fill='none' stroke='#1f77b4' stroke-width='2'/>")
    for x, y in pts:
        parts.append(f"<circle cx='{sx(x):.1f}' cy='{sy(y):.1f}' r='2.5' fill='#1f77b4'/>")
    parts += [f"<text x='{pad}' y='{height - 8}' font-size='11'>round {x0}</text>",
              f"<text x='{width - pad}' y='{height - 8}' font-size='11' "
              f"text-anchor='end'>round {x1}</text>",
              f"<text x='4' y='{sy(y1) + 4:.1f}' font-size='11'>{y1:.4g}</text>",
              f"<text x='4' y='{sy(y0) + 4:.1f}' font-size='11'>{y0:.4g}</text>", "</svg>"]
    return "".join(parts)


def status_page(v: dict[str, Any]) -> str:
    """The HTML status page of one :meth:`Coordinator.ops_view` snapshot (every value escaped)."""
    e = html.escape
    run, rnd = v["run"], v["round"]
    done, total = v["rounds_done"], run["rounds"]
    if v["finished"]:
        where = "finished"
    elif rnd:
        where = (f"round {rnd['number']} of {total} open for {rnd['open_s']:.0f} s: "
                 f"{len(rnd['arrived'])} of {len(rnd['selected'])} updates in")
    else:
        where = f"{done} of {total} rounds done; waiting for clients"
    rows = []
    for s in v["sites"]:
        progress = (f"{s['local_step']} / {s['local_steps']}" if s["local_steps"] else "")
        seen = "" if s["last_seen_s"] is None else f"{s['last_seen_s']:.1f} s ago"
        expert = "" if s["expert_return"] is None else f"{s['expert_return']:.4g}"
        rows.append(f"<tr class='site {e(s['state'])}'><td>{s['index']}</td>"
                    f"<td>{e(s['client_id'])}</td><td class='state'>{e(s['state'])}</td>"
                    f"<td>{progress}</td><td>{seen}</td><td>{expert}</td></tr>")
    last = next((r for r in reversed(v["history"]) if "true_return_mean" in r), None)
    experts = [s["expert_return"] for s in v["sites"] if s["expert_return"] is not None]
    pct = 100.0 * done / total if total else 0.0
    dashed = "; dashed: the clients' expert returns" if experts else ""
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta http-equiv="refresh" content="{REFRESH_S}">
<title>fmlirl server: {e(run['env'])}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; color: #222; }}
table {{ border-collapse: collapse; }} td, th {{ padding: 3px 10px; border-bottom: 1px solid #ddd; }}
.bar {{ width: 560px; height: 14px; background: #eee; }} .fill {{ height: 14px; background: #2ca02c; }}
.muted {{ color: #888; }} .silent .state, .offline .state {{ color: #c00; }}
.training .state {{ color: #1f77b4; }} .pushed .state {{ color: #2ca02c; }}
</style></head><body>
<h1>fmlirl: {e(run['env'])}</h1>
<p>{e(run['aggregate'])} aggregation of {e(', '.join(run['groups']) or 'nothing')}, M = {total},
T = {run['local_steps']}; {v['updates_accepted']} updates counted.</p>
<h2>Round</h2>
<p id="where">{e(where)}</p>
<div class="bar"><div class="fill" style="width: {pct:.1f}%"></div></div>
<p class="muted">{done} of {total} rounds completed</p>
<h2>Sites ({len(v['sites'])})</h2>
<table id="sites"><tr><th>index</th><th>client</th><th>state</th><th>local step</th>
<th>last seen</th><th>expert return</th></tr>
{''.join(rows)}
</table>
<h2>True return</h2>
<p id="last-return">{'' if last is None else
    f"round {last['round']}: {last['true_return_mean']:.4g} (mean over clients)"}</p>
{_curve_svg(v['history'], experts)}
<p class="muted">Mean over the clients that evaluated the global model{dashed}.</p>
<p class="muted">Read-only; refreshed every {REFRESH_S} s. Metrics: <a href="/metrics">/metrics</a>,
<a href="/status.json">/status.json</a>.</p>
</body></html>
"""


class OpsServer:
    """The HTTP server of the operators' view, on a thread of its own."""

    def __init__(self, view: View, calls: Calls, host: str, port: int) -> None:
        registry = CollectorRegistry(auto_describe=False)
        registry.register(FederationCollector(view, calls))
        self.registry = registry

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                path = self.path.split("?", 1)[0]
                try:
                    if path == "/metrics":
                        body, kind = generate_latest(registry), "text/plain; version=0.0.4"
                    elif path == "/status.json":
                        body = finite_json(view(), "/status.json").encode()
                        kind = "application/json"
                    elif path in ("/", "/index.html"):
                        body, kind = status_page(view()).encode(), "text/html; charset=utf-8"
                    else:
                        self.send_error(404, "not found")
                        return
                except Exception as exc:  # a failed snapshot answers 500, the server goes on
                    log.warning("operators' view failed", path=path, error=str(exc)[:200])
                    self.send_error(500, "internal error")
                    return
                self.send_response(200)
                self.send_header("Content-Type", kind)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, format: str, *args: Any) -> None:
                return  # scrapes every few seconds would flood the log

        self.httpd = ThreadingHTTPServer((host, port), Handler)
        self.httpd.daemon_threads = True
        self.port = int(self.httpd.server_address[1])
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="fmlirl-ops",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self._thread.join(5)
