#!/usr/bin/env python
"""Load test of the urbanlight service on the loopback interface (issue 7), bounded in clients and time.

    python scripts/loadtest.py                                  # start a server on the shipped weights, 50 x 60 s
    python scripts/loadtest.py --clients 10 --duration 15 --random-weights --preset tiny
    python scripts/loadtest.py --url http://127.0.0.1:8000 --pid 1234 --out report.json   # a running server
    python scripts/loadtest.py --hostile 3          # plus 3 clients sending hostile uploads (issue 27)

``--clients`` closed-loop clients run for ``--duration`` seconds. Each repeatedly sends one request of the mix:
``/v1/estimate`` (one of a few small photos, so the feature cache hits, and now and then a fresh one, so the cache
is exercised up to its bound), ``/v1/render`` (the codes of a first estimate under a random sun) and ``/healthz``.
Requests are raw httpx calls without retries, so every failure is counted once, by kind: ``5xx`` (a server error),
``503`` (shed by admission control), ``4xx``, ``timeout`` (no answer within ``--timeout``), ``dropped`` (the
connection failed or closed before an answer) and ``other``.

Before the measured run, ``--prime`` new photos fill the feature cache and ``--warmup`` seconds of the same load
warm the server up. Memory is judged flat when RSS grows less than ``--max-rss-growth-mb`` over the second half of
the measured run: a leak or an unbounded cache keeps growing there, while lazily built buffers and allocator
arenas settle in the first half (``growth`` from the end of the warm-up is reported too). Besides the clients, a
separate process polls ``/healthz`` every ``--healthz-every`` seconds (``healthz_probe`` in the report, what a load
balancer sees; its p99 is the target): the mix's own ``/healthz`` latencies also count the load generator's
event-loop delays behind its 50 other clients.

With ``--hostile N``, N more clients send hostile uploads in turn for the whole run: a 40,000,000x1 and a
10,000,000x4 PNG (the server must refuse them from the header, 422) and a 32,000x1,000 one (32 MP at the 32:1
limit: it must be answered, 200, decoded reduced); their latencies are reported under ``hostile`` and any other
answer counts as an error. ``healthz_probe`` then shows whether /healthz stays on time with them in flight.

The report (stdout, and ``--out`` as JSON) gives per endpoint the count, throughput, p50/p99/max latency; the
errors by kind; the server's RSS after the warm-up and at the end (and the peak, sampled every 0.5 s) when its
process is known (started here, ``--pid``, or found listening on the port); and whether the targets of issue 7 were
met: zero errors, none shed, ``healthz_probe`` p99 under ``--healthz-p99-ms`` and flat RSS.
Exit status: 0 targets met, 1 missed, 2 bad arguments or no server.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import ipaddress
import json
import os
import random
import socket
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Awaitable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlparse

import httpx
import numpy as np
from PIL import Image

__all__ = ["main", "run", "LoadConfig", "percentile"]

MAX_CLIENTS = 500
MAX_DURATION_S = 900.0
ENDPOINTS = ("estimate", "render", "healthz")
"""Endpoints of the clients' mix."""
PROBE = "healthz_probe"
"""/healthz as polled by a separate process at a fixed rate (what a load balancer sees); the mix's own /healthz
latencies also hold the load generator's event-loop delays behind its other clients' work."""
ERROR_KINDS = ("5xx", "503", "4xx", "timeout", "dropped", "other")
HOSTILE = "hostile"
"""Uploads of ``--hostile`` clients (issue 27): extreme aspect ratios the server must refuse from the header (422)
and a large image within the limits it must decode reduced (200); any other answer counts as an error."""
HOSTILE_UPLOADS = {"40000000x1": ((40_000_000, 1), 422), "10000000x4": ((10_000_000, 4), 422),
                   "32000x1000": ((32_000, 1_000), 200)}
"""Hostile kinds: (PNG size, the status the server must answer)."""


@dataclass
class LoadConfig:
    """What to run; see ``--help`` for every field."""

    url: str
    clients: int = 50
    duration_s: float = 60.0
    timeout_s: float = 120.0
    mix: dict[str, float] = field(default_factory=lambda: {"estimate": 0.5, "render": 0.3, "healthz": 0.2})
    warmup_s: float = 10.0
    prime: int = 40
    photos: int = 4
    fresh_photo_rate: float = 0.3
    healthz_every_s: float = 0.25
    seed: int = 0
    pid: int | None = None
    healthz_p99_ms: float = 100.0
    hostile: int = 0
    hostile_kinds: tuple[str, ...] = ("40000000x1", "10000000x4", "32000x1000")
    max_rss_growth_mb: float = 50.0


# ------------------------------------------------------------------------------------------------ statistics
def percentile(values: list[float], q: float) -> float | None:
    """The q-th percentile (0..100, linear interpolation) of values; None when empty."""
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if values else None


def summarize(latencies_ms: list[float], elapsed_s: float) -> dict:
    """Count, throughput and latency percentiles of one endpoint's answered requests."""
    r = lambda v: None if v is None else round(v, 2)  # noqa: E731
    return {"count": len(latencies_ms), "throughput_rps": round(len(latencies_ms) / max(elapsed_s, 1e-9), 3),
            "p50_ms": r(percentile(latencies_ms, 50)), "p99_ms": r(percentile(latencies_ms, 99)),
            "max_ms": r(max(latencies_ms) if latencies_ms else None)}


@dataclass
class Tally:
    """Latencies of successful requests per endpoint and failures per (endpoint, kind)."""

    latencies_ms: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    errors: dict[str, dict[str, int]] = field(default_factory=lambda: defaultdict(lambda: defaultdict(int)))
    examples: list[str] = field(default_factory=list)

    def error(self, endpoint: str, kind: str, what: str) -> None:
        self.errors[endpoint][kind] += 1
        if len(self.examples) < 10:
            self.examples.append(f"{endpoint}: {kind}: {what[:200]}")

    def total_errors(self) -> dict[str, int]:
        out = {k: 0 for k in ERROR_KINDS}
        for per in self.errors.values():
            for k, n in per.items():
                out[k] += n
        return out


def error_kind(status: int) -> str | None:
    """Error kind of an HTTP status (None for success)."""
    if status < 400:
        return None
    if status == 503:
        return "503"
    return "5xx" if status >= 500 else "4xx"


# ------------------------------------------------------------------------------------------------ workload
def photo_jpeg(seed: int, w: int = 480, h: int = 360) -> bytes:
    """A small photo-like JPEG: a sky gradient over a darker, noisy ground; distinct bytes for each seed."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, h)[:, None, None]
    sky = (1 - t) * rng.uniform(0.3, 0.6, 3) + t * rng.uniform(0.7, 1.0, 3)
    a = np.broadcast_to(sky, (h, w, 3)).copy()
    horizon = int(h * rng.uniform(0.35, 0.6))
    a[horizon:] = rng.uniform(0.2, 0.5, 3)
    a += rng.normal(0.0, 0.04, a.shape)
    buf = io.BytesIO()
    Image.fromarray((np.clip(a, 0, 1) * 255).astype(np.uint8)).save(buf, format="JPEG", quality=85)
    return buf.getvalue()


def variant(jpeg: bytes, n: int) -> bytes:
    """The same JPEG with a comment segment holding ``n``: the picture is unchanged, its bytes (and sha256) differ."""
    payload = f"urbanlight loadtest {n}".encode()
    return jpeg[:2] + b"\xff\xfe" + (len(payload) + 2).to_bytes(2, "big") + payload + jpeg[2:]


class Workload:
    """Draws the requests of the mix (deterministic from the seed)."""

    def __init__(self, cfg: LoadConfig, codes: dict):
        self.cfg = cfg
        self.rng = random.Random(cfg.seed)
        self.photos = [photo_jpeg(cfg.seed * 1000 + i) for i in range(cfg.photos)]
        self.codes = codes
        self._fresh = 0
        names, weights = zip(*[(k, v) for k, v in cfg.mix.items() if v > 0])
        self.names, self.weights = list(names), list(weights)
        self.hostile = ([(k, hostile_png(*HOSTILE_UPLOADS[k][0]), HOSTILE_UPLOADS[k][1]) for k in cfg.hostile_kinds]
                        if cfg.hostile else [])

    def endpoint(self) -> str:
        return self.rng.choices(self.names, self.weights)[0]

    def fresh_photo(self) -> bytes:
        """A photo the server has not seen (a cache miss)."""
        self._fresh += 1
        return variant(self.rng.choice(self.photos), self._fresh)

    def estimate_form(self, fresh: bool | None = None) -> tuple[dict, dict]:
        """(files, data) of one /v1/estimate: a repeated photo or, if ``fresh`` (default: at ``fresh_photo_rate``),
        a new one."""
        if fresh is None:
            fresh = self.rng.random() < self.cfg.fresh_photo_rate
        photo = self.fresh_photo() if fresh else self.rng.choice(self.photos)
        pts = [[self.rng.uniform(0, 479), self.rng.uniform(0, 359)] for _ in range(self.rng.randint(0, 3))]
        outputs = self.rng.choice(["global,local", "global,local,sh", "global,local,panoramas"])
        return {"image": ("photo.jpg", photo, "image/jpeg")}, {"pixels": json.dumps(pts), "outputs": outputs}

    def render_body(self) -> dict:
        """One /v1/render: the warm-up estimate's codes under a random sun, 0 to 2 local codes."""
        n = self.rng.randint(0, 2)
        return {"sky_code": self.codes["sky_code"], "sun_code": self.codes["sun_code"],
                "sun": {"azimuth_deg": self.rng.uniform(-180, 180), "elevation_deg": self.rng.uniform(-5, 90)},
                "local_codes": [self.codes["local_code"]] * n}


def hostile_png(w: int, h: int) -> bytes:
    """A w x h PNG of one colour: a 40,000,000x1 one is 116 KB on the wire and 120 MB decoded."""
    buf = io.BytesIO()
    Image.new("RGB", (w, h), (90, 140, 200)).save(buf, format="PNG")
    return buf.getvalue()


def failure_kind(exc: Exception) -> str:
    """Kind of a request that got no answer: ``timeout``, ``dropped`` (connection failed or closed) or ``other``."""
    if isinstance(exc, httpx.TimeoutException):
        return "timeout"
    if isinstance(exc, (httpx.NetworkError, httpx.RemoteProtocolError)):
        return "dropped"
    return "other"


async def timed(tally: Tally, ep: str, request: Awaitable[httpx.Response]) -> None:
    """Await one request; record its latency, or its failure by kind (no failure ends the run)."""
    t0 = time.perf_counter()
    try:
        r = await request
    except Exception as e:  # noqa: BLE001 - counted, whatever it is
        tally.error(ep, failure_kind(e), repr(e))
        return
    kind = error_kind(r.status_code)
    if kind is None:
        tally.latencies_ms[ep].append((time.perf_counter() - t0) * 1e3)
    else:
        tally.error(ep, kind, f"{r.status_code} {r.text}")


async def one_request(http: httpx.AsyncClient, work: Workload, tally: Tally) -> None:
    """Send one request of the mix and record its latency or its failure."""
    ep = work.endpoint()
    if ep == "estimate":
        files, data = work.estimate_form()
        request = http.post("/v1/estimate", files=files, data=data)
    elif ep == "render":
        request = http.post("/v1/render", json=work.render_body())
    else:
        request = http.get("/healthz")
    await timed(tally, ep, request)


async def client_loop(http: httpx.AsyncClient, work: Workload, tally: Tally, deadline: float) -> None:
    while time.perf_counter() < deadline:
        await one_request(http, work, tally)


async def hostile_loop(http: httpx.AsyncClient, uploads: list[tuple[str, bytes, int]], tally: Tally,
                       deadline: float, start: int) -> None:
    """One hostile client: the uploads in turn (fit cycling resize, pad, crop), each answer checked against the
    status the server must give it."""
    fits = ("resize", "pad", "crop")
    i = start
    while time.perf_counter() < deadline:
        kind, data, expect = uploads[i % len(uploads)]
        t0 = time.perf_counter()
        try:
            r = await http.post("/v1/estimate", files={"image": (f"{kind}.png", data, "image/png")},
                                data={"fit": fits[i % 3], "pixels": "[[0, 0]]"})
        except Exception as e:  # noqa: BLE001 - counted, whatever it is
            tally.error(HOSTILE, failure_kind(e), f"{kind}: {e!r}")
        else:
            if r.status_code == expect:
                tally.latencies_ms[HOSTILE].append((time.perf_counter() - t0) * 1e3)
            else:
                tally.error(HOSTILE, error_kind(r.status_code) or "other", f"{kind}: {r.status_code} {r.text}")
        i += 1


def probe(url: str, seconds: float, every_s: float) -> dict:
    """Poll /healthz every ``every_s`` for ``seconds`` with a blocking client: {"latencies_ms", "errors"}."""
    lat: list[float] = []
    errors: dict[str, int] = defaultdict(int)
    deadline = time.perf_counter() + seconds
    with httpx.Client(base_url=url, timeout=30.0) as http:
        while time.perf_counter() < deadline:
            t0 = time.perf_counter()
            try:
                kind = error_kind(http.get("/healthz").status_code)
            except Exception as e:  # noqa: BLE001 - counted, whatever it is
                kind = failure_kind(e)
            if kind is None:
                lat.append((time.perf_counter() - t0) * 1e3)
            else:
                errors[kind] += 1
            time.sleep(max(0.0, every_s - (time.perf_counter() - t0)))
    return {"latencies_ms": lat, "errors": dict(errors)}


async def probe_process(url: str, seconds: float, every_s: float, tally: Tally) -> None:
    """Run :func:`probe` in a child process (``--probe``) and add its results to ``tally`` under PROBE."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, str(Path(__file__).resolve()), "--probe", url, "--duration", str(seconds),
        "--healthz-every", str(every_s), stdout=asyncio.subprocess.PIPE)
    out, _ = await proc.communicate()
    if proc.returncode != 0:
        tally.error(PROBE, "other", f"the /healthz probe process exited with status {proc.returncode}")
        return
    res = json.loads(out)
    tally.latencies_ms[PROBE].extend(res["latencies_ms"])
    for kind, n in res["errors"].items():
        tally.errors[PROBE][kind] += n


async def phase(http: httpx.AsyncClient, work: Workload, tally: Tally, cfg: LoadConfig, seconds: float) -> float:
    """``cfg.clients`` clients and the /healthz probe process for ``seconds``; returns the elapsed time."""
    t0 = time.perf_counter()
    deadline = t0 + seconds
    await asyncio.gather(probe_process(cfg.url, seconds, cfg.healthz_every_s, tally),
                         *(client_loop(http, work, tally, deadline) for _ in range(cfg.clients)),
                         *(hostile_loop(http, work.hostile, tally, deadline, i) for i in range(cfg.hostile)))
    return time.perf_counter() - t0


async def prime_cache(http: httpx.AsyncClient, work: Workload, tally: Tally, n: int, clients: int) -> None:
    """``n`` estimates of new photos, ``clients`` at a time: the feature cache is full before RSS is measured."""
    todo = iter(range(n))

    async def one() -> None:
        for _ in todo:
            files, data = work.estimate_form(fresh=True)
            await timed(tally, "estimate", http.post("/v1/estimate", files=files, data=data))

    await asyncio.gather(*(one() for _ in range(max(1, min(clients, n)))))


async def warm_up(http: httpx.AsyncClient, cfg: LoadConfig) -> dict:
    """One estimate (its codes feed the renders) and one render, so model start-up costs stay out of the run."""
    r = await http.post("/v1/estimate", files={"image": ("p.jpg", photo_jpeg(cfg.seed * 1000), "image/jpeg")},
                        data={"pixels": "[[240, 300]]"})
    r.raise_for_status()
    j = r.json()
    codes = {"sky_code": j["global"]["sky_code"], "sun_code": j["global"]["sun_code"],
             "local_code": j["pixels"][0]["local_code"]}
    r = await http.post("/v1/render", json={**{k: codes[k] for k in ("sky_code", "sun_code")}, "sun": None})
    r.raise_for_status()
    return codes


# ------------------------------------------------------------------------------------------------ memory
def rss_mb(pid: int | None) -> float | None:
    """Resident set size of a process in MiB (None when unknown or gone)."""
    if pid is None:
        return None
    import psutil

    try:
        return psutil.Process(pid).memory_info().rss / 2**20
    except psutil.Error:
        return None


async def sample_rss(pid: int | None, out: list[float], stop: asyncio.Event, every_s: float = 0.5) -> None:
    while not stop.is_set():
        v = rss_mb(pid)
        if v is not None:
            out.append(v)
        try:
            await asyncio.wait_for(stop.wait(), every_s)
        except TimeoutError:
            pass


def listening_pid(port: int) -> int | None:
    """The pid of the process listening on a local TCP port, if it can be seen."""
    import psutil

    try:
        for c in psutil.net_connections(kind="tcp"):
            if c.status == psutil.CONN_LISTEN and c.laddr and c.laddr.port == port and c.pid:
                return c.pid
    except (psutil.Error, OSError):
        pass
    return None


# ------------------------------------------------------------------------------------------------ the run
async def run(cfg: LoadConfig) -> dict:
    """Run the load and return the report (see the module docstring)."""
    n = cfg.clients + cfg.hostile + 4
    limits = httpx.Limits(max_connections=n, max_keepalive_connections=n)
    async with httpx.AsyncClient(base_url=cfg.url, timeout=cfg.timeout_s, limits=limits) as http:
        codes = await warm_up(http, cfg)
        work = Workload(cfg, codes)
        rss = {"idle": rss_mb(cfg.pid)}
        warm = Tally()
        await prime_cache(http, work, warm, cfg.prime, cfg.clients)
        if cfg.warmup_s > 0:
            await phase(http, work, warm, cfg, cfg.warmup_s)
        rss["before"] = rss_mb(cfg.pid)
        samples: list[float] = []
        stop = asyncio.Event()
        sampler = asyncio.create_task(sample_rss(cfg.pid, samples, stop))
        tally = Tally()
        elapsed = await phase(http, work, tally, cfg, cfg.duration_s)
        stop.set()
        await sampler
        rss["after"] = rss_mb(cfg.pid)
        health = (await http.get("/healthz")).json()
    return report(cfg, tally, warm, elapsed, rss, samples, health)


def report(cfg: LoadConfig, tally: Tally, warm: Tally, elapsed: float, rss: dict[str, float | None],
           rss_samples: list[float], health: dict) -> dict:
    """The JSON report, with the verdict on the targets (errors of the warm-up phase count against them too)."""
    per = {ep: {**summarize(tally.latencies_ms.get(ep, []), elapsed),
                "errors": {k: v for k, v in tally.errors.get(ep, {}).items()}}
           for ep in (*ENDPOINTS, PROBE, *((HOSTILE,) if cfg.hostile else ()))}
    measured, warm_errors = tally.total_errors(), warm.total_errors()
    errors = {k: measured[k] + warm_errors[k] for k in ERROR_KINDS}
    answered = sum(p["count"] for p in per.values())
    before, after = rss["before"], rss["after"]
    growth = None if before is None or after is None else round(after - before, 1)
    mid = rss_samples[len(rss_samples) // 2] if rss_samples else None
    late = None if mid is None or after is None else round(after - mid, 1)
    hz_p99 = per[PROBE]["p99_ms"]
    targets = {
        "zero_errors": sum(v for k, v in errors.items() if k != "503") == 0,
        "none_shed_503": errors["503"] == 0,
        "healthz_p99_ms_below": None if hz_p99 is None else hz_p99 < cfg.healthz_p99_ms,
        "rss_flat_second_half": None if late is None else late < cfg.max_rss_growth_mb,
    }
    return {
        "config": {k: v for k, v in vars(cfg).items() if k != "pid"},
        "elapsed_s": round(elapsed, 3),
        "requests": answered + sum(measured.values()),
        "throughput_rps": round(answered / max(elapsed, 1e-9), 3),
        "endpoints": per,
        "errors": errors,
        "warmup": {"primed_photos": cfg.prime, "seconds": cfg.warmup_s,
                   "answered": sum(len(v) for v in warm.latencies_ms.values()), "errors": warm_errors},
        "error_examples": warm.examples + tally.examples,
        "rss_mb": {"pid": cfg.pid, **{k: _round(v) for k, v in rss.items()},
                   "peak": _round(max(rss_samples) if rss_samples else None), "growth": growth,
                   "second_half_growth": late,
                   "timeline": [_round(v) for v in rss_samples[::10]]},
        "server_after": health,
        "targets": targets,
        "ok": all(v is not False for v in targets.values()),
    }


def _round(v: float | None) -> float | None:
    return None if v is None else round(v, 1)


# ------------------------------------------------------------------------------------------------ server
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def started_server(args: argparse.Namespace, startup_timeout_s: float = 180.0):
    """``python -m service`` on a free loopback port; yields (url, pid) and stops it afterwards."""
    port = free_port()
    cmd = [sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"]
    if args.weights:
        cmd += ["--weights", str(args.weights)]
    if args.random_weights:
        cmd += ["--random-weights", "--preset", args.preset]
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(root), os.environ.get("PYTHONPATH")]))}
    proc = subprocess.Popen(cmd, cwd=root, env=env)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc, startup_timeout_s)
        yield url, proc.pid
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def wait_ready(url: str, proc: subprocess.Popen | None, timeout_s: float) -> None:
    """Poll /healthz until it answers 200; raise RuntimeError if the server exits or never answers."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"the server exited with status {proc.returncode} during start-up")
        try:
            if httpx.get(f"{url}/healthz", timeout=2.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise RuntimeError(f"no answer from {url}/healthz within {timeout_s:g} s")


def check_loopback(url: str) -> None:
    """Refuse any URL whose host is not a loopback address (this tool never loads a remote machine)."""
    host = urlparse(url).hostname or ""
    if host == "localhost":
        return
    try:
        if ipaddress.ip_address(host).is_loopback:
            return
    except ValueError:
        pass
    raise SystemExit(f"loadtest: {url}: only loopback servers (127.0.0.0/8, ::1, localhost) may be load-tested")


# ------------------------------------------------------------------------------------------------ command line
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="loadtest.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--url", help="a running server on loopback (default: start one on a free port)")
    p.add_argument("--pid", type=int, help="pid of the --url server, for its RSS (default: the port's listener)")
    p.add_argument("--weights", type=Path, help="checkpoint of the started server (default: the shipped weights)")
    p.add_argument("--random-weights", action="store_true", help="start the server with random weights of --preset")
    p.add_argument("--preset", default="tiny", help="preset of --random-weights (default tiny)")
    p.add_argument("--clients", type=int, default=50, help=f"concurrent clients, 1..{MAX_CLIENTS} (default 50)")
    p.add_argument("--duration", type=float, default=60.0, help=f"seconds, up to {MAX_DURATION_S:g} (default 60)")
    p.add_argument("--warmup", type=float, default=10.0,
                   help="seconds of the same load before the measured run (default 10)")
    p.add_argument("--timeout", type=float, default=120.0, help="per-request timeout in s (default 120)")
    p.add_argument("--mix", default="estimate=0.5,render=0.3,healthz=0.2", help="endpoint weights")
    p.add_argument("--prime", type=int, default=40,
                   help="new photos estimated before the warm-up, to fill the feature cache (default 40 > the "
                        "default cache_size 32)")
    p.add_argument("--photos", type=int, default=4, help="distinct repeated photos (default 4)")
    p.add_argument("--fresh-photo-rate", type=float, default=0.3,
                   help="share of estimates with a new photo, i.e. a cache miss (default 0.3)")
    p.add_argument("--healthz-every", type=float, default=0.25, help="period of the /healthz probe in s (default 0.25)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--healthz-p99-ms", type=float, default=100.0, help="target of /healthz p99 (default 100)")
    p.add_argument("--max-rss-growth-mb", type=float, default=50.0,
                   help="most RSS growth over the second half of the run for flat memory (default 50)")
    p.add_argument("--hostile", type=int, default=0,
                   help="more clients sending hostile uploads in turn (issue 27): " + ", ".join(HOSTILE_UPLOADS)
                        + " PNGs; the extreme aspect ratios must be refused (422), the large one answered (200)")
    p.add_argument("--hostile-kinds", default=",".join(HOSTILE_UPLOADS), help="which hostile uploads, in turn")
    p.add_argument("--out", type=Path, help="write the JSON report here")
    p.add_argument("--probe", metavar="URL", help=argparse.SUPPRESS)  # internal: the /healthz probe process
    a = p.parse_args(argv)
    if not 1 <= a.clients <= MAX_CLIENTS:
        p.error(f"--clients must be in 1..{MAX_CLIENTS}")
    if not 0 < a.duration <= MAX_DURATION_S or not 0 <= a.warmup <= MAX_DURATION_S:
        p.error(f"--duration must be in (0, {MAX_DURATION_S:g}] and --warmup in [0, {MAX_DURATION_S:g}]")
    if not 0 <= a.hostile <= 16:
        p.error("--hostile must be in 0..16")
    a.hostile_kinds = tuple(k.strip() for k in a.hostile_kinds.split(",") if k.strip())
    if not a.hostile_kinds or any(k not in HOSTILE_UPLOADS for k in a.hostile_kinds):
        p.error(f"--hostile-kinds: choose from {list(HOSTILE_UPLOADS)}")
    if a.url and (a.weights or a.random_weights):
        p.error("--weights/--random-weights start a server: not with --url")
    try:
        a.mix = parse_mix(a.mix)
    except ValueError as e:
        p.error(f"--mix: {e}")
    return a


def parse_mix(text: str) -> dict[str, float]:
    """``"estimate=0.5,render=0.3,healthz=0.2"`` -> weights; unknown endpoints or no positive weight: ValueError."""
    mix = {}
    for part in filter(None, (s.strip() for s in text.split(","))):
        name, _, w = part.partition("=")
        if name not in ENDPOINTS:
            raise ValueError(f"unknown endpoint {name!r}; choose from {ENDPOINTS}")
        mix[name] = float(w)
    if not any(v > 0 for v in mix.values()) or any(v < 0 for v in mix.values()):
        raise ValueError("weights must be >= 0 with at least one > 0")
    return mix


def config_from(a: argparse.Namespace, url: str, pid: int | None) -> LoadConfig:
    return LoadConfig(url=url, clients=a.clients, duration_s=a.duration, timeout_s=a.timeout, mix=a.mix,
                      warmup_s=a.warmup, prime=a.prime, photos=a.photos, fresh_photo_rate=a.fresh_photo_rate,
                      healthz_every_s=a.healthz_every, seed=a.seed, pid=pid, healthz_p99_ms=a.healthz_p99_ms,
                      max_rss_growth_mb=a.max_rss_growth_mb, hostile=a.hostile, hostile_kinds=a.hostile_kinds)


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    if a.probe:
        print(json.dumps(probe(a.probe, a.duration, a.healthz_every)))
        return 0
    try:
        if a.url:
            url = a.url.rstrip("/")
            check_loopback(url)
            wait_ready(url, None, 10.0)
            rep = asyncio.run(run(config_from(a, url, a.pid or listening_pid(urlparse(url).port or 80))))
        else:
            with started_server(a) as (url, pid):
                rep = asyncio.run(run(config_from(a, url, pid)))
    except (RuntimeError, httpx.HTTPError) as e:
        print(f"loadtest: {e}", file=sys.stderr)
        return 2
    text = json.dumps(rep, indent=2)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")
    return 0 if rep["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
