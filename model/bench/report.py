"""The bench's markdown table and plot (latency against sun error and against panorama RMSE)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["write_markdown", "write_plot", "format_table"]


def _f(v, nd: int = 1, unit: str = "") -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{nd}f}{unit}"
    return f"{v}{unit}"


def _lat(res: dict, n: str, c: str) -> str:
    st = res["latency"].get(n, {}).get(c)
    if not st or st.get("p50_ms") is None:
        return "–"
    return f"{st['p50_ms']:.0f} / {st['p90_ms']:.0f}"


def format_table(res: dict) -> str:
    """Markdown: machine line, latency / memory / speed-up table, accuracy table, savings, targets."""
    m = res["machine"]
    flags = ", ".join(k for k in ("amx_bf16", "avx512f", "avx512_bf16", "avx2") if m.get(k)) or "none"
    lines = [f"Machine: {m['cpu']}, {m['cores']} cores ({flags}; class {m['isa_class']}), torch {m['torch']}, "
             f"{m['threads']} threads; load average {m.get('loadavg_start')} at the start, "
             f"{m.get('loadavg_end')} at the end" + (
                 f"; other processes used {100 * m['others_cpu_fraction']:.1f} % of the CPU time during the run"
                 if m.get("others_cpu_fraction") is not None else "") +
             f". Bench wall time {res.get('wall_s', 0):.0f} s.", ""]
    if m.get("warning"):
        lines[0:0] = [f"**Warning: {m['warning']}.**", ""]
    cases = ["global", "px1", "px4", "px16"]
    lines.append("| variant | precision | local decoder | visibility | " + " | ".join(
        f"{c} p50 / p90 ms" for c in cases) + " | 1 img + 4 px GFLOP | peak RSS MB | speed-up vs reference/paper "
        "(px4) | vs same model's reference (px4) |")
    lines.append("|" + "---|" * (4 + len(cases) + 4))
    for n, v in res["variants"].items():
        ident = v["identity"]
        st = res["latency"].get(n, {}).get("px4") or {}
        lines.append(f"| {n} | {ident.get('precision', '–')} | {ident.get('local_decoder', '–')} | "
                     f"{ident.get('visibility', '–')} | " + " | ".join(_lat(res, n, c) for c in cases) +
                     f" | {_f(st.get('gflop'))} | {_f(res['memory'].get(n, {}).get('peak_rss_mb'), 0)} | "
                     f"{_f(st.get('speedup_vs_reference_paper'), 2, 'x')} | "
                     f"{_f(st.get('speedup_vs_reference_same_model'), 2, 'x')} |")
    if res.get("accuracy"):
        n = next(iter(res["accuracy"].values())).get("n_samples")
        dn = next((d.get("n_samples") for d in res.get("drift", {}).values()), n)
        lines += ["", f"Accuracy on the first {n} held-out samples (model.eval's metrics) and the relative change "
                  f"with bf16 instead of fp32{'' if dn == n else f' (on the first {dn})'}:", "",
                  "| mode | sun E_ang mean ° | no-sun acc. | local log MAE | local RMSE (linear) "
                  "| local RMSE w/o sun |"
                  " diffuse relight RMSE | probe lit/shadow acc. | bf16 drift: sun E_ang | bf16 drift: local RMSE |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for mode, a in res["accuracy"].items():
            d = res.get("drift", {}).get(mode, {})
            pct = lambda x: "–" if x is None else f"{100 * x:.2f} %"  # noqa: E731
            lines.append(f"| {mode} | {_f(a.get('sun_E_ang_mean_deg'))} | {_f(a.get('no_sun_accuracy'), 3)} | "
                         f"{_f(a.get('local_log_mae'), 4)} | {_f(a.get('local_rmse_linear'), 2)} | "
                         f"{_f(a.get('local_rmse_linear_without_sun'), 3)} | {_f(a.get('diffuse_relight_rmse'), 4)} | "
                         f"{_f(a.get('probe_visibility_accuracy'), 3)} | {pct(d.get('sun_E_ang_mean_deg'))} | "
                         f"{pct(d.get('local_rmse_linear'))} |")
    for model, items in (res.get("savings") or {}).items():
        lines += ["", f"What each rule saves ({model} model, p50 ms, interleaved):", "",
                  "| rule | without | with | ms without | ms with | speed-up | note |", "|---|---|---|---|---|---|---|"]
        for s in items:
            lines.append(f"| {s['saving']} | {s['without']} | {s['with']} | {_f(s['without_ms'])} | "
                         f"{_f(s['with_ms'])} | {_f(s['speedup'], 2, 'x')} | {s.get('note', '')} |")
    pt = res.get("precision_table") or []
    if pt:
        lines += ["", "bf16 autocast against fp32, per mode (p50 ms, interleaved in the same run; speed-up = fp32 / "
                  "bf16):", "", "| mode | model | case | fp32 ms | bf16 ms | bf16 speed-up |",
                  "|---|---|---|---|---|---|"]
        for r in pt:
            lines.append(f"| {r['mode']} | {r['model']} | {r['case']} | {_f(r['fp32_p50_ms'], 0)} | "
                         f"{_f(r['bf16_p50_ms'], 0)} | {_f(r['bf16_speedup'], 2, 'x')} |")
    od = res.get("output_drift") or {}
    if od:
        lines += ["", "Output change bf16 vs fp32 on the same photos (shipped model, no labels: bounds the held-out "
                  "drift of sun E_ang by the angle and of the local RMSE by the panoramas' RMS difference):", "",
                  "| mode | photos x pixels | sunny | sun angle mean / max ° | local RMS diff (abs) "
                  "| local RMS diff / RMS | dome RMS diff / RMS |", "|---|---|---|---|---|---|---|"]
        for mode, d in od.items():
            lines.append(f"| {mode} | {d['images']} x {d['pixels']} | {d['sunny']} | "
                         f"{_f(d.get('sun_angle_mean_deg'), 3)} / {_f(d.get('sun_angle_max_deg'), 3)} | "
                         f"{_f(d.get('local_abs_rms'), 4)} | {_f(d.get('local_rel_rms'), 5)} | "
                         f"{_f(d.get('dome_rel_rms'), 5)} |")
    pc = res.get("policy_check") or {}
    if pc.get("modes"):
        lines += ["", f"Precision policy check (model.runtime.MEASURED, class {pc['precision_class']}: bf16 only where "
                  f"faster in every timed case and drift <= {100 * pc['drift_limit']:.0f} %):", "",
                  "| mode | bf16 speed-up min / max | drift | drift from | this run implies | policy | agrees |",
                  "|---|---|---|---|---|---|---|"]
        for mode, r in pc["modes"].items():
            dr = "–" if r["drift"] is None else f"{100 * r['drift']:.2f} %"
            lines.append(f"| {mode} | {_f(r['bf16_speedup_min'], 2, 'x')} / {_f(r['bf16_speedup_max'], 2, 'x')} | "
                         f"{dr} | {r['drift_from']} | {r['implied']} | {r['policy']} | {_f(r['agrees'])} |")
    t = res.get("targets") or {}
    if t:
        lines += ["", f"Targets of issue 6 (machine class {t.get('machine_class')}; {t.get('note')}):", ""]
        for k, v in t.items():
            if isinstance(v, dict):
                checks = ", ".join(f"{a}={b}" for a, b in v.items() if a.startswith("passed"))
                lines.append(f"- {k}: {_f(v.get('value'), 2)} ({checks})")
    return "\n".join(lines) + "\n"


def write_markdown(res: dict, path: Path) -> str:
    md = format_table(res)
    Path(path).write_text(md)
    return md


def write_plot(res: dict, path: Path, case: str = "px4") -> bool:
    """Latency (case p50, shipped model) against sun error and against local panorama RMSE; False without data."""
    acc = res.get("accuracy") or {}
    pts = []
    for mode, a in acc.items():
        st = res["latency"].get(f"{mode}/shipped", {}).get(case) or {}
        if st.get("p50_ms"):
            pts.append((mode, st["p50_ms"], a.get("sun_E_ang_mean_deg"), a.get("local_rmse_linear_without_sun"),
                        a.get("local_log_mae")))
    if not pts:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    ref = (res["latency"].get("reference/shipped", {}).get(case) or {}).get("p50_ms")
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), dpi=110)
    for ax, col, label in ((axes[0], 2, "sun direction error E_ang, mean (°)"),
                           (axes[1], 3, "local panorama RMSE (linear, w/o sun 3×3)")):
        for i, p in enumerate(pts):
            if p[col] is None:
                continue
            ax.scatter(p[1], p[col], s=40)
            ax.annotate(f"{p[0]} ({p[1]:.0f} ms)", (p[1], p[col]), textcoords="offset points",
                        xytext=(6, 6 + 11 * i))
        best = next((p for p in pts if p[0] == "best"), None)
        if ref and best and best[col] is not None:
            ax.scatter(ref, best[col], marker="x", color="grey")
            ax.annotate("reference path\n(same outputs as best)", (ref, best[col]), textcoords="offset points",
                        xytext=(5, -22), color="grey", fontsize=8)
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.margins(x=0.25, y=0.25)
        ax.set_xlabel(f"latency of 1 image + {case[2:]} pixels, p50 (ms, log)")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    m = res["machine"]
    fig.suptitle(f"urbanlight quality modes — {m['cpu']}, {m['threads']} threads, torch {m['torch']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True
