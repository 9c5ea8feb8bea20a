"""Recipes: every step that makes a shipped checkpoint, in order, resumable; ``--tiny`` runs one on generated data.

    python -m model.train recipe urbanlight-small --data ~/.cache/urbanlight/data/train \\
        [--data ~/.cache/urbanlight/data/train_photo] --domes ~/.cache/urbanlight/data/domes \\
        --val ~/.cache/urbanlight/data/val_ood [--out model/weights/urbanlight-small.pt] [--from-shipped STEP]
    python -m model.train recipe urbanlight-small --tiny
    python -m model.train recipe urbanlight-small-v2 --data DIR [--data DIR] --domes DIR --val-domes DIR \
        --val-probes DIR --val DIR [--val DIR ...] [--warm-from FILE] [--from-shipped STEP --from-weights FILE]

A recipe builds its model preset (random weights and the ImageNet-pretrained trunk; the architecture is fixed from
then on) in one run directory (default ``$URBANLIGHT_HOME/runs/recipe-NAME``) and runs its steps there, each a
stage preset of ``python -m model.train`` with the recipe's settings. The run's ``meta.recipe`` records every step
(stage, preset, settings, data, status, wall time); a rerun skips the steps it finished and resumes the one it was
in; a run without ``model.pt`` that ``model/weights/progress`` holds (``python -m model.train progress save``) is
restored from there first (``--fresh`` starts anew). ``--from-shipped STEP`` starts a new run from the shipped
weights instead (or from ``--from-weights FILE``; the architecture must be the recipe's model) and runs STEP and
the steps after it; the earlier steps are recorded as taken from those weights. A ``warm-start`` step (stage
``recipe``) copies the estimator networks it names from ``--warm-from FILE`` (default: the shipped weights), whose
estimator must be built alike; the step records what it copied. ``--save-progress MINUTES`` saves the run's
progress into git's ``model/weights/progress`` that often and when the recipe ends. Validated steps choose on
``--val`` (samples), ``--val-domes`` (stage 1's plateau) or ``--val-probes`` (stage 2's plateau). ``--out``
exports the result (the recipe goes into the checkpoint's meta and its card).

Data: ``--data`` is repeatable: one directory of full samples (probes; stage 2, stage 3, the SH head) and at most
one of photo-only samples, which the photo steps read instead when given. ``--domes`` holds the dome shards.

``--tiny`` renders a handful of samples and domes with the generator's fastest settings (under ``RUN/tiny-data``),
runs every step for a few iterations on them, exports, evaluates the export on a rendered held-out scene and sends
one request to the HTTP service started on it (``python -m service``): the recipe's plumbing end to end.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

__all__ = ["Step", "Recipe", "RECIPES", "TINY_SETTINGS", "ProgressSaver", "add_parser", "cmd_recipe", "make_tiny_data"]


@dataclass(frozen=True)
class Step:
    """One step of a recipe: a stage preset with settings, recorded in ``meta.stages`` under ``name``."""

    name: str
    stage: str
    preset: str
    reads: str
    """Which of the recipe's inputs it reads: "domes", "domes+samples", "samples" (full samples), "photos" (the
    photo-only directory when given, else the full samples) or "photos+samples" (the photos of both)."""
    settings: dict = field(default_factory=dict)
    """Config settings over the preset's defaults (``--set KEY=VALUE``)."""
    validated: bool = False
    """The step keeps the weights that score best on the recipe's validation sets (``--val``)."""
    val: str = "samples"
    """What a validated step is given as ``--val``: "samples" (every ``--val``), "domes" (``--val-domes``, one
    directory of dome shards) or "probes" (``--val-probes``, one directory of full samples)."""


@dataclass(frozen=True)
class Recipe:
    name: str
    model: str
    """Model preset the recipe builds."""
    steps: tuple[Step, ...]
    summary: str
    fp16: tuple[str, ...] = ()
    """Networks the export stores as float16 unless ``--fp16`` says otherwise (the 25 MB file limit)."""


RECIPES: dict[str, Recipe] = {
    "urbanlight-small": Recipe(
        name="urbanlight-small", model="urbanlight-small",
        summary="the shipped model/weights/urbanlight-small.pt and its SH add-on; settings are those of the shipped "
                "file's stage records (whose step counts were cut to the CPU time there was)",
        steps=(
            Step("stage1", "stage1", "default", "domes", {"steps": 2000, "lr": 5e-4}),
            Step("sun-energy", "stage1", "sun-energy", "domes+samples", {"steps": 1200}),
            Step("stage2", "stage2", "default", "samples", {"steps": 4000, "batch": 8, "lr": 5e-4}),
            Step("global-heads", "finetune", "global-heads", "photos", {"steps": 4000}),
            Step("stage3", "stage3", "default", "samples", {"steps": 2000, "lr": 2e-4, "sun_sigma_deg": 6.0}),
            Step("heads", "finetune", "heads", "photos", {"steps": 1000}),
            Step("sun-position", "finetune", "sun-position", "photos", {"steps": 1500, "lr": 3e-4}),
            Step("sun-code", "finetune", "sun-code", "photos", {"steps": 600}),
            Step("irradiance", "finetune", "irradiance", "photos", {"steps": 1500}),
            Step("visibility", "finetune", "visibility", "photos", {"steps": 1500, "lr": 1.5e-4}),
            Step("trunk-sun", "finetune", "trunk-sun", "photos+samples", {"steps": 1500, "eval_every": 100},
                 validated=True),
            Step("sh-head", "finetune", "sh-head", "samples", {"steps": 4000}),
        ), fp16=("visibility_head", "sky_code_head", "sun_code_head", "sun_irradiance_head")),
    "urbanlight-small-v2": Recipe(
        name="urbanlight-small-v2", model="small-v2",
        summary="the small-v2 model (sphere decoders): both autoencoders trained until they reconstruct (plateau "
                "schedule, stop rule), the trunk, hourglass, visibility and sun-position heads warm-started from "
                "--warm-from (the shipped weights), the code heads and stage 3's local branch fitted to the new "
                "codes, then the trunk's sun and the SH add-on",
        steps=(
            Step("stage1", "stage1", "plateau", "domes", {"eval_every": 600}, validated=True, val="domes"),
            Step("sun-energy", "stage1", "sun-energy", "domes+samples", {"steps": 1200, "energy_measure": "splat"}),
            Step("stage2", "stage2", "plateau", "samples", validated=True, val="probes"),
            Step("warm", "recipe", "warm-start", "weights",
                 {"parts": ["backbone", "local_feature", "visibility_head", "sun_position_head"]}),
            Step("global-heads", "finetune", "global-heads", "photos", {"steps": 600}),
            Step("stage3", "stage3", "default", "samples", {"steps": 400, "lr": 2e-4, "sun_sigma_deg": 6.0}),
            Step("heads", "finetune", "heads", "photos", {"steps": 1000}),
            Step("sun-code", "finetune", "sun-code", "photos", {"steps": 600}),
            Step("irradiance", "finetune", "irradiance", "photos", {"steps": 1500}),
            Step("trunk-sun", "finetune", "trunk-sun", "photos+samples", {"steps": 1500, "eval_every": 100},
                 validated=True),
            Step("sh-head", "finetune", "sh-head", "samples", {"steps": 4000}),
        ), fp16=("visibility_head", "sky_code_head", "sun_code_head", "sun_irradiance_head", "sun_position_head")),
}
"""Named recipes."""

TINY_SETTINGS = {"steps": 2, "batch": 2, "precision": "fp32", "log_every": 1, "n_shift": 1, "eval_every": 1,
                 "val_n": 4, "extract_batch": 4}
"""What ``--tiny`` sets in every step (where the step's config has the setting): a few iterations of each."""
TINY_SH_BATCH = 16
"""The SH head's batch under ``--tiny`` (probes, not photos)."""


# ------------------------------------------------------------------------------------------------------ data


def make_tiny_data(root: Path, threads: int | None = None) -> dict[str, Path]:
    """Render (or reuse) the tiny data under ``root``: 3 scenes x 2 lightings of full samples, 2 photo-only samples,
    one shard of 32 domes, and one held-out scene for the evaluation; the generator's ``test`` quality (Mitsuba's
    fastest settings; scalar_rgb where libLLVM 19 is missing)."""
    from model.synth.cli import main as synth

    root = Path(root)
    out = {"train": root / "train", "photos": root / "train_photo", "domes": root / "domes",
           "heldout": root / "heldout"}
    t = ["--threads", str(threads)] if threads else []
    q = ["--quality", "test"]
    jobs = [
        (out["train"], ["generate", "--out", str(out["train"]), "--seeds", "0:3", "--lightings", "2", *q, *t], 6),
        (out["photos"], ["generate", "--out", str(out["photos"]), "--seeds", "20000:20002", "--photo-only",
                         "--lightings", "1", *q, *t], 2),
        (out["heldout"], ["generate", "--out", str(out["heldout"]), "--seeds", "1000000:1000001", "--lightings",
                          "1", *q, *t], 1),
    ]
    for d, argv, n in jobs:
        if len([p for p in d.glob("*") if (p / "meta.json").is_file()]) < n:
            if synth(argv) != 0:
                raise SystemExit(f"rendering the tiny data failed: python -m model.synth {' '.join(argv)}")
    if not list(out["domes"].glob("*.npz")):
        if synth(["domes", "--out", str(out["domes"]), "--seeds", "0:32", "--per-shard", "32", *t]) != 0:
            raise SystemExit("rendering the tiny domes failed")
    return out


def _kind(d: Path) -> str:
    """"photos" for a directory of photo-only samples, "samples" for full ones (from its first sample's meta)."""
    for p in sorted(Path(d).iterdir()):
        meta = p / "meta.json"
        if meta.is_file():
            m = json.loads(meta.read_text())
            return "photos" if m.get("kind") == "photo" or not m.get("pixels") else "samples"
    raise SystemExit(f"--data {d}: no samples (no */meta.json)")


def _inputs(args) -> dict[str, Path]:
    dirs = [Path(d).expanduser() for d in (args.data or [])]
    by: dict[str, list[Path]] = {"samples": [], "photos": []}
    for d in dirs:
        if not d.is_dir():
            raise SystemExit(f"--data {d}: no such directory")
        by[_kind(d)].append(d)
    if len(by["samples"]) != 1 or len(by["photos"]) > 1:
        raise SystemExit(f"recipe --data: give one directory of full samples and at most one of photo-only samples "
                         f"(got {len(by['samples'])} and {len(by['photos'])})")
    if not args.domes or not Path(args.domes).expanduser().is_dir():
        raise SystemExit("recipe: give --domes DIR (dome shards: python -m model.synth domes)")
    ins = {"samples": by["samples"][0], "domes": Path(args.domes).expanduser()}
    ins["photos"] = by["photos"][0] if by["photos"] else ins["samples"]
    ins["val"] = [Path(v).expanduser() for v in (getattr(args, "val", None) or [])]
    for v in ins["val"]:
        if not v.is_dir():
            raise SystemExit(f"--val {v}: no such directory")
    for key in ("val_domes", "val_probes"):
        v = getattr(args, key, None)
        if v:
            if not Path(v).expanduser().is_dir():
                raise SystemExit(f"--{key.replace('_', '-')} {v}: no such directory")
            ins[key] = Path(v).expanduser()
    return ins


# ----------------------------------------------------------------------------------------------------- steps


def step_settings(step: Step, tiny: bool) -> dict:
    """The settings a step runs with: the recipe's, and under ``tiny`` those of :data:`TINY_SETTINGS` its config
    has."""
    from model.train.config import get_preset

    s = dict(step.settings)
    if tiny and step.stage != RECIPE_STAGE:
        names = {f.name for f in fields(get_preset(step.stage, step.preset).config_class())}
        s.update({k: v for k, v in TINY_SETTINGS.items() if k in names})
        if step.preset == "sh-head":
            s["batch"] = TINY_SH_BATCH
    return s


RECIPE_STAGE = "recipe"
"""The stage of a step the recipe carries out itself (no ``python -m model.train`` stage): ``warm-start``."""
WARM_PARTS = ("backbone", "local_feature", "visibility_head", "sun_position_head", "sky_code_head", "sun_code_head",
              "local_code_head", "sun_irradiance_head")
"""The estimator networks a ``warm-start`` step may copy (by the names of ``python -m model info``)."""


def warm_start(m, source, parts: list[str], label: str) -> dict:
    """Copy the estimator networks ``parts`` of the checkpoint ``source`` (a :class:`model.facade.LightingModel`)
    into ``m``; both must build them alike (the same estimator config). Returns the step's record."""
    bad = sorted(set(parts) - set(WARM_PARTS))
    if bad:
        raise SystemExit(f"warm-start: {bad} are not estimator networks that can be warm-started "
                         f"({', '.join(WARM_PARTS)})")
    if source.cfg.estimator != m.cfg.estimator:
        raise SystemExit(f"warm-start: {label} has another estimator ({source.preset!r}) than the run's "
                         f"({m.preset!r}); its networks cannot be copied")
    sds = source.state_dicts()
    missing = [n for n in parts if n not in sds]
    if missing:
        raise SystemExit(f"warm-start: {label} has no weights for {missing}")
    m.load_state_dicts({n: sds[n] for n in parts}, source=label)
    return {"from": label, "from_version": source.meta.get("version"), "parts": list(parts), "done": True,
            "source_stages": sorted(source.meta.get("stages", {}))}


def step_argv(step: Step, run: Path, ins: dict[str, Path], settings: dict) -> list[str]:
    argv = [step.stage, "--run", str(run), "--preset", step.preset, "--as", step.name, "--no-progress"]
    if "domes" in step.reads:
        argv += ["--domes", str(ins["domes"])]
    if step.reads == "photos+samples":
        argv += ["--data", str(ins["photos"])] + (["--data", str(ins["samples"])]
                                                  if ins["samples"] != ins["photos"] else [])
    elif "samples" in step.reads:
        argv += ["--data", str(ins["samples"])]
    elif step.reads == "photos":
        argv += ["--data", str(ins["photos"])]
    if step.validated:
        if step.val == "samples":
            for v in ins.get("val", []):
                argv += ["--val", str(v)]
        else:
            key = f"val_{step.val}"
            if not ins.get(key):
                raise SystemExit(f"recipe step {step.name}: give --val-{step.val} DIR (its validation set)")
            argv += ["--val", str(ins[key])]
    for k, v in settings.items():
        argv += ["--set", f"{k}={json.dumps(v)}"]
    return argv


def _start(run: Path, recipe: Recipe, args, names: list[str]) -> dict:
    """The run's recipe record: read from its model.pt, or a new run made (the model built, or the shipped weights
    with ``--from-shipped``)."""
    from model.config import get_config
    from model.facade import LightingModel
    from model.train.cli import same_architecture

    path = run / "model.pt"
    if not path.exists() and not args.tiny and not args.from_shipped and not getattr(args, "fresh", False):
        from model.train.progress import MANIFEST, progress_dir, restore_progress

        saved = progress_dir(run)
        if (saved / MANIFEST).is_file() and json.loads((saved / MANIFEST).read_text()).get("recipe") == recipe.name:
            man = restore_progress(saved, run)
            print(f"recipe {recipe.name}: {run} restored from {saved} (saved {man['saved_at']} on "
                  f"{man['machine']}; --fresh starts anew)", flush=True)
    if path.exists():
        rec = LightingModel.load(path).meta.get("recipe")
        if not rec or rec.get("name") != recipe.name:
            raise SystemExit(f"{path} is not a run of recipe {recipe.name!r}: use another --run")
        if args.from_shipped and (rec.get("from_shipped") != args.from_shipped
                                  or rec.get("from_weights", "the shipped weights") != _from_label(args)):
            raise SystemExit(f"{run} was started {'from the shipped weights at ' + rec['from_shipped'] if rec.get('from_shipped') else 'from scratch'}; "
                             "--from-shipped applies to a new run only")
        return rec
    rec = {"name": recipe.name, "model": recipe.model, "tiny": bool(args.tiny), "from_shipped": args.from_shipped,
           "from_weights": _from_label(args), "order": names, "steps": {},
           "started_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    if args.from_weights and not args.from_shipped:
        raise SystemExit("--from-weights FILE goes with --from-shipped STEP (the step the run starts at)")
    if args.from_shipped:
        if args.from_shipped not in names:
            raise SystemExit(f"--from-shipped {args.from_shipped}: not a step of {recipe.name} ({', '.join(names)})")
        src = Path(args.from_weights).expanduser() if args.from_weights else None
        if src is not None and not src.is_file():
            raise SystemExit(f"--from-weights {src}: no such weights file")
        m = LightingModel.load(src)
        label = _from_label(args)
        if not same_architecture(m.cfg, get_config(recipe.model)):
            raise SystemExit(f"{label} is not a {recipe.model!r} model ({m.preset!r}): it cannot start "
                             f"recipe {recipe.name}")
        m.meta.setdefault("stages", {})
        m.meta["started_from"] = label
        for n in names[:names.index(args.from_shipped)]:
            rec["steps"][n] = {"status": "from shipped", "from": label}
    else:
        m = LightingModel.build(recipe.model, seed=args.seed)
        m.meta = {"name": recipe.name, "preset": recipe.model, "backbone": m.cfg.estimator.backbone, "stages": {},
                  "random_weights": True, "seed": args.seed}
    m.meta["recipe"] = rec
    run.mkdir(parents=True, exist_ok=True)
    m.save(path)
    return rec


def _from_label(args) -> str | None:
    """What a run started at a step starts from: the ``--from-weights`` file, else "the shipped weights"."""
    if not getattr(args, "from_shipped", None):
        return None
    w = getattr(args, "from_weights", None)
    return str(Path(w).expanduser().resolve()) if w else "the shipped weights"


class ProgressSaver:
    """Every ``minutes``, ``python -m model.train progress save --run RUN`` in a niced subprocess (a subprocess:
    saving rebuilds a model, which reseeds torch's global generator, and must not touch the training process)."""

    def __init__(self, run: Path, minutes: float) -> None:
        import threading

        if minutes <= 0:
            raise SystemExit(f"--save-progress {minutes:g}: give minutes > 0")
        self.run, self.period = Path(run), float(minutes) * 60.0
        self.saves = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="progress-saver", daemon=True)
        self._thread.start()

    def command(self) -> list[str]:
        return [sys.executable, "-m", "model.train", "progress", "save", "--run", str(self.run)]

    def save(self) -> bool:
        cmd = self.command()
        if os.name == "posix":
            cmd = ["nice", "-n", "10", *cmd]
        r = subprocess.run(cmd, capture_output=True, text=True)
        self.saves += 1
        last = ((r.stdout if r.returncode == 0 else r.stderr) or "").strip().splitlines()[-1:]
        print(f"recipe: progress save {'done' if r.returncode == 0 else 'failed'}: {''.join(last)}", flush=True)
        return r.returncode == 0

    def _loop(self) -> None:
        while not self._stop.wait(self.period):
            self.save()

    def stop(self, final: bool = False) -> None:
        self._stop.set()
        self._thread.join()
        if final:
            self.save()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_and_ask(weights: Path, photo: Path, timeout_s: float = 120.0) -> dict:
    """Start ``python -m service`` on ``weights`` on a free loopback port, send one ``POST /v1/estimate`` with
    ``photo`` and two pixels, stop the server; returns {status, seconds to start, seconds of the request, keys}."""
    import httpx

    port = _free_port()
    env = {**os.environ, "URBANLIGHT_WEIGHTS": str(weights)}
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "service", "--port", str(port), "--weights", str(weights),
                             "--log-level", "warning"], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        while True:
            if proc.poll() is not None:
                raise SystemExit(f"the service on {weights} exited during start-up:\n"
                                 f"{proc.stdout.read().decode(errors='replace')[-3000:]}")
            try:
                if httpx.get(f"{url}/healthz", timeout=2.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.perf_counter() - t0 > timeout_s:
                raise SystemExit(f"the service on {weights} did not answer /healthz within {timeout_s:.0f} s")
            time.sleep(0.2)
        t_start = time.perf_counter() - t0
        t1 = time.perf_counter()
        r = httpx.post(f"{url}/v1/estimate", files={"image": (photo.name, photo.read_bytes(), "image/png")},
                       data={"pixels": "[[160, 200], [40, 220]]", "outputs": "global,local,visibility"},
                       timeout=timeout_s)
        out = {"status": r.status_code, "start_s": round(t_start, 1), "request_s": round(time.perf_counter() - t1, 2)}
        if r.status_code != 200:
            raise SystemExit(f"POST /v1/estimate on the recipe's weights answered {r.status_code}: {r.text[:500]}")
        body = r.json()
        out["keys"] = sorted(body)
        out["sun_probability"] = (body.get("global") or {}).get("sun_probability")
        return out
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def cmd_recipe(args) -> int:
    from model.facade import LightingModel
    from model.train.cli import build_parser, cmd_export, run_path, run_stage

    recipe = RECIPES[args.name]
    t_all, c_all = time.perf_counter(), time.process_time()
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    run = run_path(args.run or f"recipe-{recipe.name}{'-tiny' if args.tiny else ''}")
    timing: dict[str, float] = {}
    if args.tiny:
        t0 = time.perf_counter()
        tiny = make_tiny_data(run / "tiny-data", threads=args.threads)
        timing["render_s"] = round(time.perf_counter() - t0, 1)
        args.data, args.domes = [str(tiny["train"]), str(tiny["photos"])], str(tiny["domes"])
        args.val = [str(tiny["photos"])]
        args.val_domes, args.val_probes = str(tiny["domes"]), str(tiny["train"])
    ins = _inputs(args)
    names = [s.name for s in recipe.steps]
    for step in recipe.steps:
        if step.validated and step.val != "samples" and f"val_{step.val}" not in ins:
            raise SystemExit(f"recipe {recipe.name}: step {step.name} chooses on a validation set: give "
                             f"--val-{step.val} DIR")
        if step.validated and step.val == "samples" and not ins.get("val"):
            raise SystemExit(f"recipe {recipe.name}: step {step.name} chooses on validation samples: give --val DIR "
                             f"(clean photos of other scenes; repeatable)")
    rec = _start(run, recipe, args, names)
    rec["data"] = {k: str(v) for k, v in ins.items()}
    saver = ProgressSaver(run, args.save_progress) if getattr(args, "save_progress", None) else None
    m = LightingModel.load(run / "model.pt")  # held in memory from step to step
    try:
        for step in recipe.steps:
            st = rec["steps"].get(step.name, {})
            if st.get("status") in ("done", "from shipped"):
                origin = f" ({st['from']})" if "from" in st else ""
                print(f"recipe {recipe.name}: {step.name} {st['status']}{origin}, skipped", flush=True)
                continue
            settings = step_settings(step, rec.get("tiny", False))
            t0, c0 = time.perf_counter(), time.process_time()
            if step.stage == RECIPE_STAGE:  # warm-start: networks copied from --warm-from
                src = Path(args.warm_from).expanduser() if args.warm_from else None
                if src is not None and not src.is_file():
                    raise SystemExit(f"--warm-from {src}: no such weights file")
                label = str(src.resolve()) if src is not None else "the shipped weights"
                print(f"recipe {recipe.name}: {step.name}: {', '.join(settings['parts'])} from {label}", flush=True)
                m.meta.setdefault("stages", {})[step.name] = warm_start(m, LightingModel.load(src),
                                                                        settings["parts"], label)
            else:
                argv = step_argv(step, run, ins, settings)
                print(f"recipe {recipe.name}: {step.name}: python -m model.train {' '.join(argv)}", flush=True)
                _, m = run_stage(build_parser().parse_args(argv), run, m)
            rec["steps"][step.name] = {"stage": step.stage, "preset": step.preset, "reads": step.reads,
                                       "settings": settings, "status": "done",
                                       "wall_s": round(time.perf_counter() - t0, 1),
                                       "cpu_s": round(time.process_time() - c0, 1)}
            rec["finished_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
            m.meta["recipe"] = rec
            m.save(run / "model.pt")
    finally:  # the last state of the run, also when a step failed
        if saver is not None:
            saver.stop(final=True)
    out = Path(args.out) if args.out else (run / "export" / f"{recipe.name}.pt" if args.tiny else None)
    result = {"run": str(run), "steps": {n: rec["steps"][n].get("wall_s") for n in names},
              "steps_cpu_s": {n: rec["steps"][n].get("cpu_s") for n in names}}
    if out is not None:
        t0 = time.perf_counter()
        fp16 = args.fp16 if args.fp16 is not None else ",".join(recipe.fp16)
        cmd_export(argparse.Namespace(out=str(out), fp16=fp16, metrics=None, notes=None, extra=None), run)
        timing["export_s"] = round(time.perf_counter() - t0, 1)
        result["weights"] = str(out)
    if args.tiny:
        from model.eval.run import main as eval_main

        t0 = time.perf_counter()
        ev = run / "export" / "eval.json"
        if eval_main(["--data", str(tiny["heldout"]), "--weights", str(out), "--baseline-data", str(tiny["train"]),
                      "--out", str(ev), "--no-progress"]) != 0:
            raise SystemExit("recipe --tiny: the evaluation of the exported weights failed")
        timing["eval_s"] = round(time.perf_counter() - t0, 1)
        result["eval"] = str(ev)
        t0 = time.perf_counter()
        photo = sorted(tiny["heldout"].glob("*/image.png"))[0]
        result["http"] = serve_and_ask(out, photo)
        timing["http_s"] = round(time.perf_counter() - t0, 1)
    timing["total_s"] = round(time.perf_counter() - t_all, 1)
    timing["cpu_s"] = round(time.process_time() - c_all, 1)  # this process (the service's is not counted)
    result["timing"] = timing
    (run / "recipe_result.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    return 0


def add_parser(sub) -> None:
    """The ``recipe`` command of ``python -m model.train``."""
    lines = []
    for r in RECIPES.values():
        lines.append(f"{r.name} (model preset {r.model}): {r.summary}")
        lines += [f"  {i + 1:>2}. {s.name:<13} {s.stage + ' --preset ' + s.preset:<32} reads {s.reads:<13} "
                  f"{json.dumps(s.settings)}" for i, s in enumerate(r.steps)]
    p = sub.add_parser("recipe", help="run every step that makes a shipped checkpoint (resumable); --tiny on "
                                      "generated data", description=__doc__, epilog="\n".join(lines),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("name", choices=list(RECIPES), help="recipe")
    p.add_argument("--data", action="append", help="full samples, and optionally photo-only samples; repeatable")
    p.add_argument("--domes", help="directory of dome shards")
    p.add_argument("--val", action="append",
                   help="validation samples for the steps that keep their best validated weights; repeatable")
    p.add_argument("--val-domes", dest="val_domes",
                   help="validation dome shards of the steps that choose on domes (stage1 --preset plateau)")
    p.add_argument("--val-probes", dest="val_probes",
                   help="validation full samples of the steps that choose on probes (stage2 --preset plateau)")
    p.add_argument("--warm-from", dest="warm_from", metavar="FILE",
                   help="the checkpoint a warm-start step copies its networks from (default: the shipped weights)")
    p.add_argument("--run", help="run name or path (default: recipe-NAME, recipe-NAME-tiny with --tiny)")
    p.add_argument("--out", help="export the result here (NAME.pt, its card NAME.json and NAME-sh.pt)")
    p.add_argument("--fp16", help="networks stored as float16 by the export (see export --help; default: the "
                                  "recipe's list, '' for none)")
    p.add_argument("--from-shipped", dest="from_shipped", metavar="STEP",
                   help="a new run starts from the shipped weights (or --from-weights) and runs STEP and the steps "
                        "after it")
    p.add_argument("--from-weights", dest="from_weights", metavar="FILE",
                   help="with --from-shipped: start from this checkpoint (the recipe's model) instead")
    p.add_argument("--tiny", action="store_true",
                   help="tiny generated data, a few iterations per step, export, evaluation, one HTTP request")
    p.add_argument("--seed", type=int, default=0, help="seed of the built model's random weights")
    p.add_argument("--save-progress", dest="save_progress", type=float, metavar="MINUTES",
                   help="save the run's progress into model/weights/progress every MINUTES and when the recipe ends "
                        "(python -m model.train progress save; commit it before the machine goes)")
    p.add_argument("--fresh", action="store_true",
                   help="a run without model.pt starts anew even where model/weights/progress holds it "
                        "(python -m model.train progress)")
    p.add_argument("--threads", type=int, help="torch threads (default: all cores)")
