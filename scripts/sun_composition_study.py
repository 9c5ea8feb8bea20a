"""Study: the sun in the panoramas composed as SPEC §2.3 says (the sub-pixel splat, ``w`` from the verdict, the
sun exempt from M_sil) beside the previous composition (D_sun's decoded patch scaled to the irradiance, the sun
cut by M_sil, every point not confidently shadowed given the whole sun), on the same predictions.

    .venv/bin/python scripts/sun_composition_study.py --data DIR [--weights PATH] [--out results.json]

Prints and writes the evaluation protocol's figures (model.eval.run.Scorer: relighting, dome and local panorama
errors, sun energy) for both compositions, and per verdict the sun energy that the points' panoramas carry over the
reported ``sun_irradiance``.

With ``--uncertain-rules`` it instead compares, at the points whose verdict is "uncertain", candidate sun weights
``w`` (P(lit) = sun_visibility, 1, 0, 0.5, 1[P(lit) >= 0.5]) by their diffuse and glossy relighting RMSE against
the true panoramas (run it on a validation split).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.eval import metrics as M  # noqa: E402
from model.eval.run import Scorer, _VIS_CODE, collate, load_sample, resolve_model  # noqa: E402
from model.lighting.compose import pad_dome, weigh_sun  # noqa: E402
from model.lighting.sun import scale_sun_irradiance, sun_energy_of, sun_mask, sun_radiance  # noqa: E402
from model.data.samples import list_samples  # noqa: E402


@torch.no_grad()
def predict_both(m, image, xy_net):
    """(new, old, extra): eval predictions of the current composition and of the previous one, and per probe the
    verdict and the sun energy / reference of both."""
    out = m.estimate(image, xy_net)
    g, dome, loc = out["global"], out["dome"], out["local"]
    B, N = xy_net.shape[:2]
    # the previous dome: D_sun's patch, scaled to the irradiance, over P_sky (1 - M_sun)
    P_sun_old = torch.zeros_like(dome.P_sky)
    idx = g.has_sun.nonzero().flatten()
    if idx.numel():
        Msk = sun_mask(g.sun_dir[idx])
        dec = sun_radiance(m.sun_decoder(g.z_sun[idx], Msk), g.sun_dir[idx], m.cfg.global_ae.sun_solid_angle_norm)
        if g.sun_irradiance is not None:
            dec = scale_sun_irradiance(dec, Msk, g.sun_irradiance[idx])
        P_sun_old[idx] = dec
    G_old = dome.P_sky * (1 - dome.M_sun) + P_sun_old
    rep = lambda t: t.repeat_interleave(N, 0)  # noqa: E731
    P_new = out["P_local"].reshape(B * N, 3, 64, 128)
    M_sil = out["M_sil"].reshape(B * N, 1, 64, 128)
    w = loc.sun_weight.reshape(B * N)
    app = P_new - pad_dome(rep(dome.P_sky)) * (1 - M_sil) - w.view(-1, 1, 1, 1) * pad_dome(rep(dome.P_sun))
    upper_old = weigh_sun(rep(G_old), rep(dome.P_sky), loc.sun_on.reshape(B * N))
    P_old = pad_dome(upper_old) * (1 - M_sil) + app
    codes = torch.tensor([[_VIS_CODE[c] for c in row] for row in loc.visibility_class], dtype=torch.long)
    base = {"sun_dir": g.sun_dir, "has_sun": g.has_sun, "vis_class": codes, "vis_soft": loc.sun_visibility,
            "M_vis": out["features"].M_vis, "M_sil": out["M_sil"]}
    new = base | {"dome": dome.P_global, "P_local": out["P_local"]}
    old = base | {"dome": G_old, "P_local": P_old.reshape(B, N, 3, 64, 128)}
    # sun energy carried by each probe's panorama: P - P0 with P0 = the composition without the sun
    P0_new = P_new - w.view(-1, 1, 1, 1) * pad_dome(rep(dome.P_sun))
    P0_old = pad_dome(rep(dome.P_sky)) * (1 - M_sil) + app
    ref = rep(g.sun_irradiance if g.sun_irradiance is not None else sun_energy_of(dome.P_sun).mean(-1))
    extra = {"verdict": [c for row in loc.visibility_class for c in row], "has_sun": rep(g.has_sun),
             "ratio_new": sun_energy_of(P_new - P0_new).mean(-1) / ref.clamp_min(1e-12),
             "ratio_old": sun_energy_of(P_old - P0_old).mean(-1) / ref.clamp_min(1e-12)}
    return new, old, extra


UNCERTAIN_RULES = {"p_lit": lambda p: p, "one": lambda p: torch.ones_like(p), "zero": lambda p: torch.zeros_like(p),
                   "half": lambda p: torch.full_like(p, 0.5), "threshold_0.5": lambda p: (p >= 0.5).to(p.dtype)}


@torch.no_grad()
def uncertain_rules(m, dirs, batch: int) -> dict:
    """Relighting RMSE at the uncertain points (of sunny images) per candidate rule for their sun weight."""
    errs: dict[str, dict[str, list]] = {k: {"diffuse": [], "glossy": []} for k in UNCERTAIN_RULES}
    for s in range(0, len(dirs), batch):
        b = collate([load_sample(d) for d in dirs[s:s + batch]])
        out = m.estimate(b["image"], b["xy_net"])
        g, dome, loc = out["global"], out["dome"], out["local"]
        B, N = b["xy_net"].shape[:2]
        rep = lambda t: t.repeat_interleave(N, 0)  # noqa: E731
        unc = torch.tensor([c == "uncertain" for row in loc.visibility_class for c in row])
        keep = unc & b["valid"].reshape(-1) & rep(g.has_sun)
        if not keep.any():
            continue
        P = out["P_local"].reshape(B * N, 3, 64, 128)[keep]
        S = pad_dome(rep(dome.P_sun))[keep]
        w0 = loc.sun_weight.reshape(-1)[keep]
        P0 = P - w0.view(-1, 1, 1, 1) * S
        R_gt = M.render_spheres(b["local"].reshape(B * N, 3, 64, 128)[keep])
        p = loc.sun_visibility.reshape(-1)[keep].float()
        for name, rule in UNCERTAIN_RULES.items():
            e = M.relight_errors(P0 + rule(p).view(-1, 1, 1, 1) * S, R_gt=R_gt)
            for kind in ("diffuse", "glossy"):
                errs[name][kind] += e[kind][1].tolist()
        print(f"{min(s + batch, len(dirs))}/{len(dirs)}", file=sys.stderr)
    return {k: {kind: {"rmse_mean": sum(v) / max(len(v), 1), "n": len(v)} for kind, v in d.items()}
            for k, d in errs.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=None)
    ap.add_argument("--uncertain-rules", action="store_true", help="compare sun weights at uncertain points")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    m = resolve_model(a.weights)
    dirs = list_samples(Path(a.data))
    if a.uncertain_rules:
        res = uncertain_rules(m, dirs, a.batch)
        print(json.dumps(res, indent=1))
        if a.out:
            Path(a.out).write_text(json.dumps({"data": str(a.data), "samples": len(dirs), "rules": res}, indent=1) + "\n")
        return 0
    scorers = {"new": Scorer(), "old": Scorer()}
    per = {"new": {}, "old": {}}
    for s in range(0, len(dirs), a.batch):
        b = collate([load_sample(d) for d in dirs[s:s + a.batch]])
        if b["valid"].any():
            b["relight_gt"] = M.render_spheres(b["local"][b["valid"]])
        new, old, ex = predict_both(m, b["image"], b["xy_net"])
        scorers["new"].add(new, b)
        scorers["old"].add(old, b)
        valid = b["valid"].reshape(-1)
        for i, v in enumerate(ex["verdict"]):
            if valid[i] and bool(ex["has_sun"][i]):
                for k in ("new", "old"):
                    per[k].setdefault(v, []).append(float(ex[f"ratio_{k}"][i]))
        print(f"{min(s + a.batch, len(dirs))}/{len(dirs)}", file=sys.stderr)
    res = {k: sc.result() for k, sc in scorers.items()}
    summary = {}
    for k in ("old", "new"):
        r = res[k]
        summary[k] = {"relight_diffuse_rmse": r["relighting"]["diffuse"]["rmse"],
                      "relight_glossy_rmse": r["relighting"]["glossy"]["rmse"],
                      "relight_n": r["relighting"]["n"],
                      "local_linear_rmse": r["local"]["linear"]["rmse"], "local_log_rmse": r["local"]["log"]["rmse"],
                      "local_linear_without_sun_rmse": r["local"]["linear_without_sun"]["rmse"],
                      "dome_linear_rmse": r["dome"]["linear"]["rmse"], "dome_log_rmse": r["dome"]["log"]["rmse"],
                      "sun_energy_median_abs_log": r["sun_energy"]["abs_log_ratio"].get("median"),
                      "sun_ratio_by_verdict": {v: {"n": len(x), "mean": sum(x) / len(x), "min": min(x), "max": max(x)}
                                               for v, x in sorted(per[k].items())}}
    doc = {"data": str(a.data), "samples": len(dirs), "weights": a.weights or "default", "summary": summary,
           "metrics": res}
    print(json.dumps(summary, indent=1))
    if a.out:
        Path(a.out).write_text(json.dumps(doc, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
