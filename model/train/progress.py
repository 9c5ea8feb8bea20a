"""Training progress kept in git: a run's trained networks and its unfinished stage states, small enough to commit.

    python -m model.train progress save --run recipe-urbanlight-small-v2     (-> model/weights/progress/RUN/)
    python -m model.train progress restore --run recipe-urbanlight-small-v2  (a new machine: the run comes back)
    python -m model.train progress show [--run RUN]

A run directory lives under ``$URBANLIGHT_HOME/runs``, which a new machine does not have. ``save`` writes, under
``model/weights/progress/RUN/`` (or ``--dir``):

- ``networks.pt``: a SPEC §6 checkpoint holding the run's meta (its recipe record and stage records, redacted like
  a model card: no absolute paths) and only the networks that differ from a freshly built model of the same preset
  and seed (random weights and the ImageNet-pretrained trunk, which the code rebuilds exactly);
- the ``*.state.pt`` files of the stages still in progress (model, optimiser, schedule and random-generator state:
  what a stage resumes from), and every stage's ``*.jsonl`` log and ``*.precision.json`` probe;
- ``progress.json``: what was saved, when, on which machine, each file's size and sha256.

The networks are split over ``networks.pt``, ``networks-1.pt``, ... where one file would pass the limit; a state
file over it is left out (listed as ``skipped``: that stage starts again). ``restore`` rebuilds the model, loads
the stored networks and meta into ``RUN/model.pt`` and copies the states and logs back: the next ``recipe`` (or
stage) command resumes where the saved run was. ``recipe`` restores by itself when its run has no ``model.pt``
and ``model/weights/progress/`` holds that run (``--fresh`` starts anew). No file passes :data:`MAX_FILE_MB`;
datasets are never saved (regenerate them: the generator is seeded).
"""

from __future__ import annotations

import calendar
import hashlib
import json
import math
import shutil
import time
from pathlib import Path

import torch

__all__ = ["PROGRESS_DIR", "MAX_FILE_MB", "progress_dir", "save_progress", "restore_progress", "changed_parts",
           "add_parser", "cmd_progress"]

PROGRESS_DIR = Path(__file__).resolve().parents[1] / "weights" / "progress"
"""Where ``save`` writes by default: ``model/weights/progress/RUN`` (committed; not in the Docker image)."""
MAX_FILE_MB = 25.0
"""Largest file ``save`` writes (the repository's limit for a committed weights file)."""
NETWORKS = "networks.pt"
MANIFEST = "progress.json"
_LOG_GLOBS = ("*.jsonl", "*.precision.json")


def progress_dir(run: Path) -> Path:
    """The progress directory of a run (by its directory's name)."""
    return PROGRESS_DIR / Path(run).name


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _build(cfg, seed: int):
    """A freshly built model of ``cfg`` as a run builds it with ``seed`` (random weights, pretrained trunk)."""
    from model.facade import LightingModel

    torch.manual_seed(int(seed))
    return LightingModel(cfg, meta={})


def changed_parts(m) -> list[str]:
    """The networks of ``m`` whose weights differ from a fresh build of its config and seed."""
    a, b = m.state_dicts(), _build(m.cfg, m.meta.get("seed", 0)).state_dicts()
    out = []
    for name, sd in a.items():
        ref = b[name]
        if sd.keys() != ref.keys() or any(not torch.equal(v, ref[k]) for k, v in sd.items()):
            out.append(name)
    return out


def _in_progress_states(run: Path, meta: dict) -> list[Path]:
    """State files of stages not finished: written after the recipe's last finished step (every state file of a
    run outside a recipe)."""
    states = sorted(run.glob("*.state.pt"))
    rec = meta.get("recipe") or {}
    done_at = rec.get("finished_at")
    if not done_at:
        return states
    t_done = calendar.timegm(time.strptime(done_at, "%Y-%m-%dT%H:%M:%SZ"))
    return [p for p in states if p.stat().st_mtime > t_done]


def _machine(ci: dict) -> str:
    """The CPU in words: model, family and model number where known, cores."""
    fam = f" (family {ci['family']} model {ci['model_number']})" if ci.get("family") is not None else ""
    return f"{ci['model']}{fam}, {ci['cores']} cores"


def _shards(sds: dict[str, dict], parts: list[str], limit_bytes: float) -> list[list[str]]:
    """The networks ``parts`` grouped, in order, into files of at most ``limit_bytes`` of tensors each."""
    size = {n: sum(t.numel() * t.element_size() for t in sds[n].values()) for n in parts}
    big = [f"{n} ({size[n] / 1e6:.1f} MB)" for n in parts if size[n] > limit_bytes]
    if big:
        raise SystemExit(f"progress save: a network over the {MAX_FILE_MB:g} MB limit: {', '.join(big)}")
    out: list[list[str]] = []
    total = math.inf
    for n in parts:
        if total + size[n] > limit_bytes:
            out.append([])
            total = 0
        out[-1].append(n)
        total += size[n]
    return out or [[]]


def _network_file(i: int) -> str:
    return NETWORKS if i == 0 else NETWORKS.replace(".pt", f"-{i}.pt")


def save_progress(run: Path, out: Path | None = None) -> dict:
    """Write the run's progress (see the module doc) into ``out`` (default :func:`progress_dir`); returns the
    manifest. The networks are split over as many files as the size limit needs; a state or log file over the
    limit is left out (the manifest's ``skipped``; that stage starts again from its beginning after a restore).
    Raises SystemExit when the run has no model or one network alone is over the limit."""
    from model.checkpoint import save_checkpoint
    from model.config import config_to_dict
    from model.facade import LightingModel
    from model.redact import redact_meta
    from model.runtime import cpu_info

    run = Path(run)
    if not (run / "model.pt").is_file():
        raise SystemExit(f"progress save: {run} has no model.pt (nothing to save)")
    out = Path(out) if out is not None else progress_dir(run)
    m = LightingModel.load(run / "model.pt")
    parts = changed_parts(m)
    sds = m.state_dicts()
    limit = MAX_FILE_MB * 1e6
    groups = _shards(sds, parts, limit - 1e6)  # 1 MB for the config, the meta and the file format
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    files = []
    for i, group in enumerate(groups):
        meta = {**redact_meta(m.meta), "progress_parts": parts} if i == 0 else {"progress_shard": i}
        save_checkpoint(tmp / _network_file(i), config_to_dict(m.cfg), {n: sds[n] for n in group}, meta)
        files.append(tmp / _network_file(i))
    skipped = {}
    extra = list(_in_progress_states(run, m.meta)) + [p for pat in _LOG_GLOBS for p in sorted(run.glob(pat))]
    for p in extra:
        if p.stat().st_size > limit:
            skipped[p.name] = round(p.stat().st_size / 1e6, 1)
            print(f"progress save: {p.name} ({skipped[p.name]} MB) is over the {MAX_FILE_MB:g} MB limit: left out",
                  flush=True)
            continue
        shutil.copy2(p, tmp / p.name)
        files.append(tmp / p.name)
    rec = m.meta.get("recipe") or {}
    manifest = {
        "run": run.name, "recipe": rec.get("name"), "preset": m.cfg.name, "seed": int(m.meta.get("seed", 0)),
        "saved_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "machine": _machine(cpu_info()),
        "networks": parts, "network_files": [_network_file(i) for i in range(len(groups))],
        "steps": {n: s.get("status") for n, s in (rec.get("steps") or {}).items()},
        "stages": {k: {kk: v.get(kk) for kk in ("steps", "cpu_s", "best_val_log_mae") if kk in v}
                   for k, v in (m.meta.get("stages") or {}).items() if isinstance(v, dict)},
        "files": {p.name: {"bytes": p.stat().st_size, "sha256": _sha256(p)} for p in files},
        "skipped": skipped,
    }
    (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return manifest


def restore_progress(src: Path, run: Path) -> dict:
    """Rebuild ``run`` from a progress directory (see the module doc); returns its manifest. Refuses a run that
    already has a ``model.pt`` and files whose sha256 does not match the manifest."""
    from model.checkpoint import load_checkpoint
    from model.config import config_from_dict

    src, run = Path(src), Path(run)
    if not (src / MANIFEST).is_file():
        raise SystemExit(f"progress restore: {src} holds no {MANIFEST}")
    if (run / "model.pt").exists():
        raise SystemExit(f"progress restore: {run} already has a model.pt (restore into a new run)")
    manifest = json.loads((src / MANIFEST).read_text())
    for name, f in manifest["files"].items():
        p = src / name
        if not p.is_file() or _sha256(p) != f["sha256"]:
            raise SystemExit(f"progress restore: {p} is missing or differs from {MANIFEST}")
    net_files = manifest.get("network_files", [NETWORKS])
    cks = [load_checkpoint(src / n, required=()) for n in net_files]
    sds = {k: v for ck in cks for k, v in ck["state_dicts"].items()}
    meta = dict(cks[0]["meta"])
    parts = meta.pop("progress_parts", list(sds))
    if sorted(sds) != sorted(parts):
        raise SystemExit(f"progress restore: {src} holds networks {sorted(sds)}, its meta lists {sorted(parts)}")
    m = _build(config_from_dict(cks[0]["config"]), meta.get("seed", 0))
    m.load_state_dicts(sds, source=str(src / NETWORKS))
    m.meta = {**meta, "restored_from": {"dir": str(src), "saved_at": manifest["saved_at"], "networks": parts}}
    run.mkdir(parents=True, exist_ok=True)
    for name in manifest["files"]:
        if name not in net_files:
            shutil.copy2(src / name, run / name)
    m.save(run / "model.pt")
    return manifest


def add_parser(sub) -> None:
    p = sub.add_parser("progress", help="save a run's progress into git (model/weights/progress) or restore it",
                       description=__doc__, formatter_class=__import__("argparse").RawDescriptionHelpFormatter)
    p.add_argument("action", choices=("save", "restore", "show"))
    p.add_argument("--run", help="run name under $URBANLIGHT_HOME/runs, or a path (show: all saved runs if omitted)")
    p.add_argument("--dir", help="the progress directory (default model/weights/progress/RUN)")


def cmd_progress(args) -> int:
    from model.train.cli import run_path

    if args.action == "show":  # --dir: one progress directory, or a folder of them; else the run's, or all
        root = Path(args.dir) if args.dir else (progress_dir(run_path(args.run)) if args.run else PROGRESS_DIR)
        dirs = [root] if (root / MANIFEST).is_file() else \
            sorted(p for p in root.iterdir() if (p / MANIFEST).is_file()) if root.is_dir() else []
        for d in dirs:
            print(json.dumps(json.loads((d / MANIFEST).read_text()), indent=1))
        if not dirs:
            print(f"no saved progress in {root}")
        return 0
    if not args.run:
        raise SystemExit(f"progress {args.action}: give --run RUN")
    run = run_path(args.run)
    d = Path(args.dir) if args.dir else progress_dir(run)
    if args.action == "save":
        man = save_progress(run, d)
        size = sum(f["bytes"] for f in man["files"].values()) / 1e6
        print(f"saved {run} -> {d}: networks {', '.join(man['networks']) or 'none'}; "
              f"{len(man['files'])} files, {size:.1f} MB")
    else:
        man = restore_progress(d, run)
        print(f"restored {run} from {d} (saved {man['saved_at']} on {man['machine']}): "
              f"networks {', '.join(man['networks']) or 'none'}")
    return 0
