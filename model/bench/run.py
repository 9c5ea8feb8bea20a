"""``python -m model.bench``: latency, memory and accuracy of every quality mode, measured together in one run.

Every variant (an execution path on a model) runs in its own worker process (model.bench.worker), so its peak RSS
is its own; the workers are driven in turn, **interleaved** (every repeat times every variant once, the order
rotating), after a warm-up call of each variant and case, so a machine that slows down during the run slows all
variants alike. Variants:

- ``reference/paper``: the original's path (model.bench.reference: fp32 eager, every head incl. the full visibility
  map, pixels one by one through the renderer) on the ``paper`` preset with random weights: the speed reference;
- ``MODE/paper``: the same random ``paper`` model through each mode's path (same-architecture speed-ups; ``fast``
  with an untrained SH head of the paper width, for timing);
- ``reference/shipped`` and ``MODE/shipped``: the shipped (or ``--weights``) model, whose modes also get accuracy on
  held-out data (model.eval's metrics) and the fp32-vs-bf16 drift;
- ``fast+sh(untrained)/shipped``: only when the SH add-on is missing, the fast path's timing with an untrained head.

Cases: ``global`` (codes and sun position, no visibility map, no dome), ``px1``, ``px4``, ``px16`` (a whole request:
global lighting, dome, sun visibility, local codes and panoramas). Each with p50 / p90 over the repeats, GFLOP
(counted once), the speed-up against ``reference/paper`` and against the same model's reference. Then the measured
savings of each compute rule (model.bench.worker.savings). Writes ``bench.json``, ``bench.md`` and ``bench.png``.

Example:
    python -m model.bench                      # ~5-10 min on 2 cores; --quick for ~1 min
    python -m model.bench --weights random:tiny --reference-preset tiny --data DIR --quick   # the test's form
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from model.bench.accuracy import HEADLINE, drift
from model.bench.report import write_markdown, write_plot
from model.eval.run import _jsonable
from model.modes import MODES
from model.runtime import DRIFT_LIMIT, MEASURED, base_mode, choose_precision, cpu_class, cpu_info

__all__ = ["main", "run_bench", "machine_info", "BENCH_FORMAT"]

BENCH_FORMAT = "urbanlight-bench"
BENCH_FORMAT_VERSION = 1
FLOP_CASES = ("global", "px4")
"""Cases whose FLOPs are counted (torch.utils.flop_counter, on the warm-up call)."""
ROOT = Path(__file__).resolve().parents[2]


def machine_info(threads: int) -> dict:
    """Where the bench ran: CPU model, cores, the ISA flags that decide precision, torch, threads, load."""
    ci = cpu_info()
    cls = "amx" if ci["amx_bf16"] else ("avx512" if ci["avx512f"] else ("avx2" if ci["avx2"] else "other"))
    # isa_class keeps issue 6's three target classes; precision_class is model.runtime's (avx512_bf16 apart)
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {"cpu": ci["model"], "cores": ci["cores"], "amx_bf16": ci["amx_bf16"], "avx512f": ci["avx512f"],
            "avx512_bf16": ci["avx512_bf16"], "avx2": ci["avx2"], "isa_class": cls,
            "precision_class": cpu_class(), "family": ci.get("family"), "model_number": ci.get("model_number"),
            "mkldnn_bf16": bool(torch.ops.mkldnn._is_mkldnn_bf16_supported()), "torch": torch.__version__,
            "threads": threads, "python": sys.version.split()[0], "loadavg_start": load}  # 1, 5, 15 min


class Worker:
    """A running model.bench.worker process."""

    def __init__(self, name: str, spec: dict):
        self.name, self.spec = name, spec
        env = dict(os.environ, OMP_NUM_THREADS=str(spec["threads"]), PYTHONPATH=str(ROOT) + os.pathsep +
                   os.environ.get("PYTHONPATH", ""))
        self.p = subprocess.Popen([sys.executable, "-m", "model.bench.worker", json.dumps(spec)], cwd=str(ROOT),
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  env=env, bufsize=1)
        self.ready: dict | None = None

    def _read(self) -> dict:
        line = self.p.stdout.readline()
        if not line:
            err = self.p.stderr.read()[-3000:]
            raise RuntimeError(f"bench worker {self.name} died:\n{err}")
        return json.loads(line)

    def wait_ready(self) -> dict:
        self.ready = self._read()
        return self.ready

    def ask(self, **cmd) -> dict:
        self.p.stdin.write(json.dumps(cmd) + "\n")
        self.p.stdin.flush()
        out = self._read()
        if "error" in out:
            raise RuntimeError(f"bench worker {self.name}: {out['error']}\n{out.get('traceback', '')}")
        return out

    def close(self) -> None:
        try:
            self.p.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
            self.p.stdin.flush()
            self.p.wait(timeout=30)
        except Exception:
            self.p.kill()
            self.p.wait(timeout=10)


def _mode_spec(name: str, compile_: bool = False, precision: str | None = None) -> dict:
    d = MODES[name].to_dict()
    if compile_:
        d["compile"] = True
        d["name"] = f"{name}+compile"
    if precision is not None:
        d["precision"] = precision
        d["name"] = f"{name}@{precision}"
    return d


def _other_precision(mode: str) -> str:
    """The precision ``auto`` does not pick for a mode on this machine (its --both-precisions variant)."""
    return "bf16" if choose_precision("auto", "cpu", mode) == "fp32" else "fp32"


def precision_table(res: dict) -> list[dict]:
    """Per mode, model and case: p50 in fp32 and in bf16 (the auto variant and its @other twin) and fp32 / bf16."""
    lat, rows = res["latency"], []
    for n in lat:
        base, _, model = n.partition("/")
        if "@" not in base:
            continue
        mode, other = base.split("@")
        auto = res["variants"].get(f"{mode}/{model}", {}).get("identity", {}).get("precision")
        twin = lat.get(f"{mode}/{model}")
        if twin is None or auto == other:
            continue
        by = {other: lat[n], auto: twin}
        for c in by["fp32"]:
            a, b = (by["fp32"].get(c) or {}).get("p50_ms"), (by["bf16"].get(c) or {}).get("p50_ms")
            rows.append({"mode": mode, "model": model, "case": c, "fp32_p50_ms": a, "bf16_p50_ms": b,
                         "bf16_speedup": a / b if a and b else None})
    return rows


CARD_ERRORS = {"sun_E_ang_mean_deg": 30.05, "local_rmse_linear": 35.33}
"""Held-out errors of the shipped weights (card: heldout_metrics_v10, 367 / 500 photos), the denominators of the
label-free drift bounds when the bench has no held-out data."""


def policy_check(res: dict) -> dict:
    """What this run's figures imply for model.runtime's policy on this machine's class: per mode, bf16 only where
    it was faster in every timed case of the shipped model and its drift <= DRIFT_LIMIT (the held-out drift where
    measured, else the label-free bound from the output drift); and whether MEASURED's choice agrees."""
    cls = res["machine"].get("precision_class") or cpu_class()
    entry = MEASURED.get(cls, {})
    rows = {}
    table = [r for r in res.get("precision_table", []) if r["model"] == "shipped"]
    for mode in res.get("modes", {}):
        sp = [r["bf16_speedup"] for r in table if r["mode"] == mode and r["bf16_speedup"]]
        d = res.get("drift", {}).get(mode)
        od = res.get("output_drift", {}).get(mode)
        if d:
            drift = max(abs(d.get("sun_E_ang_mean_deg") or 0.0), abs(d.get("local_rmse_linear") or 0.0))
            how = "held-out drift"
        elif od:
            drift = max((od.get("sun_angle_mean_deg") or 0.0) / CARD_ERRORS["sun_E_ang_mean_deg"],
                        (od.get("local_abs_rms") or 0.0) / CARD_ERRORS["local_rmse_linear"])
            how = "bound from the output drift"
        else:
            drift, how = None, "not measured"
        faster = bool(sp) and min(sp) > 1.0
        implied = "bf16" if faster and drift is not None and drift <= DRIFT_LIMIT else "fp32"
        chosen = entry.get("modes", {}).get(base_mode(mode), "fp32")
        rows[mode] = {"bf16_speedup_min": min(sp) if sp else None, "bf16_speedup_max": max(sp) if sp else None,
                      "drift": drift, "drift_from": how, "implied": implied, "policy": chosen,
                      "agrees": implied == chosen}
    return {"precision_class": cls, "drift_limit": DRIFT_LIMIT, "modes": rows}


def _pct(v: list[float], q: float) -> float | None:
    return float(np.percentile(v, q)) if v else None


def _targets(res: dict) -> dict:
    """Issue 6's targets, checked on this run's numbers for this machine's class (AMX or AVX2 thresholds)."""
    cls = res["machine"]["isa_class"]
    lat = res["latency"]
    t: dict = {"machine_class": cls, "note": "AMX thresholds apply to AMX-BF16 CPUs, AVX2 thresholds to AVX2-only "
                                             "ones; an AVX-512 CPU without AMX is neither: both are shown"}

    def p50(v, case):
        return (lat.get(v, {}).get(case) or {}).get("p50_ms")

    ref, best = p50("reference/paper", "px4"), p50("best/paper", "px4")
    if ref and best:
        ratio = ref / best
        t["best_path_paper_speedup_1img_4px"] = {"value": ratio, "amx_ge": 7.0, "avx2_ge": 4.0,
                                                 "passed_amx": ratio >= 7.0, "passed_avx2": ratio >= 4.0}
    fastest = min((p50(v, "global"), v) for v in lat if v.endswith("/shipped") and not v.startswith("reference")
                  and p50(v, "global")) if lat else None
    if fastest:
        t["fastest_mode_global_ms"] = {"value": fastest[0], "variant": fastest[1], "amx_le": 15.0, "avx2_le": 60.0,
                                       "passed_amx": fastest[0] <= 15.0, "passed_avx2": fastest[0] <= 60.0}
    rss = {v: r["peak_rss_mb"] for v, r in res["memory"].items() if v.endswith("/paper") and not v.startswith("ref")}
    if rss:
        worst = max(rss.values())
        t["paper_width_peak_rss_mb"] = {"value": worst, "le": 1500.0, "passed": worst <= 1500.0, "per_variant": rss}
    dr = [abs(x) for d in res.get("drift", {}).values() for k, x in d.items()
          if x is not None and k in ("sun_E_ang_mean_deg", "local_rmse_linear")]
    if dr:
        t["bf16_drift_max"] = {"value": max(dr), "lt": 0.02, "passed": max(dr) < 0.02,
                               "over": "sun E_ang mean and local panorama RMSE, every mode"}
    return t


OTHERS_BUSY = 0.10
"""Other processes' share of the CPU time during a run above which the bench warns that it ran on a busy machine."""


def _cpu_busy_s() -> float | None:
    """CPU seconds all processes have spent busy since boot (/proc/stat; None where it cannot be read)."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = v[3] + (v[4] if len(v) > 4 else 0)  # idle + iowait
    return (sum(v[:8]) - idle) / os.sysconf("SC_CLK_TCK")


def _own_cpu_s() -> float:
    """CPU seconds of this process and its waited-for children (the bench's workers, once they have exited)."""
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def others_cpu_fraction(busy0: float | None, own0: float, wall_s: float, cores: int) -> float | None:
    """Share of the machine's CPU time that other processes used during the bench: (all busy CPU time - the
    bench's own) / (wall x cores). The load average, which remembers the last 15 minutes, is not that."""
    busy1 = _cpu_busy_s()
    if busy0 is None or busy1 is None or wall_s <= 0:
        return None
    return max(0.0, (busy1 - busy0) - (_own_cpu_s() - own0)) / (wall_s * max(1, cores))


def run_bench(a: argparse.Namespace) -> dict:
    t_start = time.perf_counter()
    busy0, own0 = _cpu_busy_s(), _own_cpu_s()
    try:
        load_start = list(os.getloadavg())
    except OSError:
        load_start = None
    threads = a.threads or torch.get_num_threads()
    modes = [m for m in a.modes.split(",") if m]
    for m in modes:
        if m not in MODES:
            raise SystemExit(f"unknown mode {m!r}; modes: {list(MODES)}")
    cases = [c for c in a.cases.split(",") if c]
    paper_cases = [c for c in (a.paper_cases or a.cases).split(",") if c and c in cases]
    data = str(a.data) if a.data and Path(a.data).is_dir() else None
    weights = a.weights or "default"
    paper = f"random:{a.reference_preset}"
    specs: dict[str, dict] = {}
    common = {"threads": threads, "data": data}
    if not a.no_paper:
        specs["reference/paper"] = {**common, "kind": "reference", "model": paper}
        for m in modes:
            specs[f"{m}/paper"] = {**common, "kind": "mode", "model": paper, "mode": _mode_spec(m), "sh": "random"}
        if a.compile:
            specs["best+compile/paper"] = {**common, "kind": "mode", "model": paper, "mode": _mode_spec("best", True)}
        if a.both_precisions:
            for m in modes:
                o = _other_precision(m)
                specs[f"{m}@{o}/paper"] = {**common, "kind": "mode", "model": paper,
                                           "mode": _mode_spec(m, precision=o), "sh": "random"}
    specs["reference/shipped"] = {**common, "kind": "reference", "model": weights}
    for m in modes:
        specs[f"{m}/shipped"] = {**common, "kind": "mode", "model": weights, "mode": _mode_spec(m),
                                 "sh": "auto", "sh_path": a.sh_weights}
    if a.both_precisions:
        for m in modes:
            o = _other_precision(m)
            specs[f"{m}@{o}/shipped"] = {**common, "kind": "mode", "model": weights,
                                         "mode": _mode_spec(m, precision=o), "sh": "auto", "sh_path": a.sh_weights}
    if a.compile:
        specs["best+compile/shipped"] = {**common, "kind": "mode", "model": weights, "mode": _mode_spec("best", True)}
    print(f"bench: {len(specs)} variants, threads {threads}, data {data or '(none: noise images, no accuracy)'}",
          file=sys.stderr, flush=True)
    workers = {n: Worker(n, s) for n, s in specs.items()}
    try:
        ready = {n: w.wait_ready() for n, w in workers.items()}
        if "fast" in modes and ready["fast/shipped"]["identity"].get("local_decoder") != "sh_head":
            n = "fast+sh(untrained)/shipped"
            workers[n] = Worker(n, {**specs["fast/shipped"], "sh": "random"})
            specs[n] = workers[n].spec
            ready[n] = workers[n].wait_ready()
        rep_of = {n: (a.paper_repeats if n.endswith("/paper") else a.repeats) for n in workers}
        cases_of = {n: (paper_cases if n.endswith("/paper") else cases) for n in workers}
        # warm-up (one call per variant and case, FLOPs counted on it), then interleaved repeats
        gflop: dict[str, dict] = {n: {} for n in workers}
        times: dict[str, dict[str, list[float]]] = {n: {c: [] for c in cases_of[n]} for n in workers}
        for n, w in workers.items():  # the FLOP-counting pass is the warm-up call (same computation)
            for c in cases_of[n]:
                gflop[n][c] = w.ask(cmd="time", case=c, image=99, flops=c in FLOP_CASES).get("gflop")
            print(f"bench: warm-up {n} ({time.perf_counter() - t_start:.0f} s)", file=sys.stderr, flush=True)
        print(f"bench: warm-up done ({time.perf_counter() - t_start:.0f} s)", file=sys.stderr, flush=True)
        names = list(workers)
        for r in range(max(rep_of.values())):
            order = names[r % len(names):] + names[:r % len(names)]
            for c in cases:
                for n in order:
                    if r < rep_of[n] and c in cases_of[n]:
                        times[n][c].append(workers[n].ask(cmd="time", case=c, image=r)["ms"])
            print(f"bench: repeat {r + 1} done ({time.perf_counter() - t_start:.0f} s)", file=sys.stderr, flush=True)
        memory = {n: w.ask(cmd="rss") for n, w in workers.items()}
        # accuracy and bf16 drift of the modes on the shipped model
        accuracy, drift_out = {}, {}
        if data and not a.no_accuracy:
            for m in modes:
                w = workers[f"{m}/shipped"]
                auto = w.ask(cmd="accuracy", data=data, limit=a.limit, precision=None)
                other = "bf16" if auto["precision"] == "fp32" else "fp32"
                accuracy[m] = {**auto["metrics"], "precision": auto["precision"], "n_samples": a.limit,
                               "wall_s": auto["wall_s"]}
                dl = min(a.limit, a.drift_limit or a.limit)
                if dl > 0:  # the drift compares both precisions on the same samples
                    base = auto if dl == a.limit else w.ask(cmd="accuracy", data=data, limit=dl,
                                                            precision=auto["precision"])
                    alt = w.ask(cmd="accuracy", data=data, limit=dl, precision=other)
                    fp32, bf16 = (base, alt) if auto["precision"] == "fp32" else (alt, base)
                    drift_out[m] = {**drift(fp32["metrics"], bf16["metrics"]), "n_samples": dl}
                print(f"bench: accuracy {m} done ({time.perf_counter() - t_start:.0f} s)", file=sys.stderr,
                      flush=True)
        output_drift = {}
        if a.output_drift > 0:
            for m in modes:
                output_drift[m] = workers[f"{m}/shipped"].ask(cmd="output_drift", images=a.output_drift, pixels=4)
                print(f"bench: output drift {m} done ({time.perf_counter() - t_start:.0f} s)", file=sys.stderr,
                      flush=True)
        savings = {}
        if not a.no_savings:
            for model in (["shipped"] if a.quick or a.no_paper else ["shipped", "paper"]):
                n = f"balanced/{model}" if f"balanced/{model}" in workers else next(
                    k for k in workers if k.endswith(f"/{model}") and not k.startswith("reference"))
                reps = a.repeats if model == "shipped" else max(2, a.paper_repeats)
                savings[model] = workers[n].ask(cmd="savings", repeats=reps, compile=a.compile,
                                                skip_bf16=_bf16_hopeless(savings.get("shipped")))["savings"]
                print(f"bench: savings {model} done ({time.perf_counter() - t_start:.0f} s)", file=sys.stderr,
                      flush=True)
    finally:
        for w in workers.values():
            w.close()
    latency: dict = {}
    for n, per_case in times.items():
        latency[n] = {}
        model = n.split("/")[-1]
        for c, v in per_case.items():
            latency[n][c] = {"p50_ms": _pct(v, 50), "p90_ms": _pct(v, 90), "n": len(v), "all_ms": v,
                             "gflop": gflop[n].get(c)}
    for n in latency:
        model = n.split("/")[-1]
        for c, st in latency[n].items():
            ref_p = (latency.get("reference/paper", {}).get(c) or {}).get("p50_ms")
            ref_m = (latency.get(f"reference/{model}", {}).get(c) or {}).get("p50_ms")
            st["speedup_vs_reference_paper"] = ref_p / st["p50_ms"] if ref_p and st["p50_ms"] else None
            st["speedup_vs_reference_same_model"] = ref_m / st["p50_ms"] if ref_m and st["p50_ms"] else None
    machine = machine_info(threads)
    machine["loadavg_start"], machine["loadavg_end"] = load_start, machine.pop("loadavg_start")
    others = others_cpu_fraction(busy0, own0, time.perf_counter() - t_start, machine["cores"] or 1)
    machine["others_cpu_fraction"] = others
    # other processes' CPU use during the run decides; the load average only where /proc/stat is not readable
    busy = others > OTHERS_BUSY if others is not None else max(load_start or [0.0]) > 0.5 * (machine["cores"] or 1)
    machine["busy"] = busy
    if busy:
        what = (f"other processes used {100 * others:.0f} % of its CPU time during the run" if others is not None
                else f"load average {load_start} on {machine['cores']} cores")
        machine["warning"] = (f"the machine was busy ({what}): "
                              "latencies are inflated and noisy (more so with several threads per worker: use "
                              "--threads 1 on a shared machine); rerun on a quiet machine for numbers to publish")
    res = {
        "format": BENCH_FORMAT, "format_version": BENCH_FORMAT_VERSION,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": ["python", "-m", "model.bench", *a.argv],
        "machine": machine,
        "settings": {"repeats": a.repeats, "paper_repeats": a.paper_repeats, "cases": cases, "paper_cases": paper_cases,
                     "limit": a.limit, "data": data, "weights": weights, "reference_preset": a.reference_preset,
                     "quick": a.quick, "drift_limit": a.drift_limit, "compile": a.compile, "interleaved": True,
                     "warmup_calls": 1},
        "variants": {n: {"spec": {k: v for k, v in specs[n].items() if k != "data"},
                         "identity": ready[n]["identity"], "parameters": ready[n]["parameters"],
                         "load_s": ready[n]["load_s"]} for n in workers},
        "modes": {m: MODES[m].to_dict() for m in modes},
        "latency": latency, "memory": memory, "accuracy": accuracy, "drift": drift_out, "savings": savings,
        "output_drift": output_drift,
        "accuracy_columns": {k: ".".join(v) for k, v in HEADLINE.items()},
    }
    res["targets"] = _targets(res)
    res["precision_table"] = precision_table(res)
    res["policy_check"] = policy_check(res)
    res["wall_s"] = time.perf_counter() - t_start
    return res


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m model.bench", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--weights", default=None, help="the model whose modes are measured (default: the shipped "
                   "weights); random:PRESET for random weights")
    p.add_argument("--sh-weights", default=None, help="SH add-on for the fast mode (default: NAME-sh.pt beside the "
                   "weights)")
    p.add_argument("--reference-preset", default="paper", help="preset of the random-weights speed reference")
    p.add_argument("--data", type=Path, default=None, help="held-out data for the accuracy columns (default: "
                   "$URBANLIGHT_HOME/data/heldout)")
    p.add_argument("--limit", type=int, default=40, help="held-out samples per accuracy run")
    p.add_argument("--drift-limit", type=int, default=None, help="held-out samples for the fp32-vs-bf16 drift "
                   "(default: --limit; 0 skips it). Where bf16 is not the chosen precision it can run 20-50x slower "
                   "than fp32 (AVX2-only CPUs): a few samples keep the run short")
    p.add_argument("--modes", default=",".join(MODES))
    p.add_argument("--cases", default="global,px1,px4,px16")
    p.add_argument("--paper-cases", default="global,px1,px4", help="cases of the paper-width variants (px16 there "
                   "adds ~2 min: the reference renders 16 paper-width panoramas one by one)")
    p.add_argument("--repeats", type=int, default=7, help="timed repeats per case (shipped model)")
    p.add_argument("--paper-repeats", type=int, default=4, help="timed repeats per case (paper width)")
    p.add_argument("--threads", type=int, default=None, help="torch threads per worker (default: torch's)")
    p.add_argument("--quick", action="store_true", help="~1-2 min: 3 repeats, 1 at paper width, 8 accuracy "
                   "samples, savings on the shipped model only")
    p.add_argument("--compile", action="store_true", help="also time best+compile variants and compile the renderer")
    p.add_argument("--no-paper", action="store_true", help="skip the paper-width variants")
    p.add_argument("--no-accuracy", action="store_true")
    p.add_argument("--both-precisions", action="store_true", help="also time every mode in the precision auto does "
                   "not pick here (MODE@bf16 / MODE@fp32 variants): the per-mode bf16 speed-up model.runtime's "
                   "policy is decided from")
    p.add_argument("--output-drift", type=int, default=0, metavar="K", help="compare each mode's outputs in bf16 "
                   "and fp32 on K photos x 4 pixels (no labels needed; bounds the held-out drift)")
    p.add_argument("--no-savings", action="store_true")
    p.add_argument("--out", type=Path, default=None, help="output directory (default: $URBANLIGHT_HOME/bench/TIME)")
    return p


def _bf16_hopeless(rows: list[dict] | None) -> str | None:
    """Why the wide model's bf16 rows need no timing: the shipped model's bf16 renderer already ran SLOW_RATIO x
    slower than fp32 on this CPU (bf16 on AVX2 took ~6 min a call at paper width, 160x fp32). None otherwise."""
    from model.bench.worker import SLOW_RATIO

    for r in rows or []:
        pair = (r.get("without"), r.get("with"))
        if pair == ("fp32", "bf16") and r.get("speedup") and r["speedup"] < 1 / SLOW_RATIO:
            return f"bf16 ran {1 / r['speedup']:.0f}x slower than fp32 on the shipped model ({r['saving']})"
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    a = build_parser().parse_args(argv)
    a.argv = list(argv)
    from model.data.paths import data_dir, home

    if a.data is None and data_dir("heldout").is_dir():
        a.data = data_dir("heldout")
    if a.quick:
        a.repeats, a.paper_repeats, a.limit = min(a.repeats, 3), 1, min(a.limit, 8)
    out = a.out or home() / "bench" / time.strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    res = _jsonable(run_bench(a))
    (out / "bench.json").write_text(json.dumps(res, indent=2, allow_nan=False) + "\n")
    md = write_markdown(res, out / "bench.md")
    plotted = write_plot(res, out / "bench.png")
    print(md)
    print(f"wrote {out / 'bench.json'}, {out / 'bench.md'}" + (f", {out / 'bench.png'}" if plotted else "")
          + f" in {res['wall_s']:.0f} s")
    return 0
