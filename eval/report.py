"""Closed-loop outputs: summary.json, trials.csv, plots, a GIF and a self-contained report.html."""
from __future__ import annotations

import base64
import csv
import html
import io
import json
from pathlib import Path

import numpy as np

from gen.core.io import atomic_path, write_json, write_text

from .closed_loop import PAPER_ROW, breakdown


def _plots(results, out: Path) -> dict[str, Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pols = list(dict.fromkeys(r.policy for r in results))
    ncols = min(2, len(pols))
    nrows = -(-len(pols) // ncols)
    # two panels a row: at 110 dpi the figure is about 1200 px wide, the report's page width
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.4 * ncols, 3.5 * nrows), squeeze=False, sharey=True)
    for ax in axes.ravel()[len(pols):]:
        ax.set_visible(False)
    for ax, p in zip(axes.ravel(), pols):
        rs = [r for r in results if r.policy == p]
        L = max(len(r.errors_m) for r in rs)
        for r in rs:
            ax.plot(np.arange(len(r.errors_m)), np.maximum(np.array(r.errors_m) * 1e3, 1e-4), color="0.6", lw=0.7)
        padded = np.array([r.errors_m + [r.errors_m[-1]] * (L - len(r.errors_m)) for r in rs]) * 1e3
        ax.plot(np.arange(L), np.maximum(np.median(padded, axis=0), 1e-4), color="C3", lw=2.2, label="median")
        ax.axhline(1.0, color="C0", ls="--", lw=0.9, label="1 mm (success)")
        ax.axhline(PAPER_ROW["median_final_error_mm"], color="C2", ls=":", lw=0.9, label="paper 0.5 mm")
        ax.set_yscale("log")
        ax.set_title(p, fontsize=12)
        ax.set_xlabel("iteration", fontsize=11)
        ax.set_ylabel("error |Δp| (mm)", fontsize=11)
        ax.tick_params(labelsize=10)
        ax.grid(True, which="major", color="0.9")
    axes[0][0].legend(fontsize=9)
    fig.tight_layout()
    paths = {"error_vs_iteration": out / "error_vs_iteration.png", "final_error_hist": out / "final_error_hist.png"}
    with atomic_path(paths["error_vs_iteration"]) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7.0, 3.6))
    allv = np.array([max(r.final_error_m * 1e3, 1e-4) for r in results])
    bins = np.logspace(np.log10(allv.min()) - 0.1, np.log10(allv.max()) + 0.1, 25)
    for p in pols:
        ax.hist([max(r.final_error_m * 1e3, 1e-4) for r in results if r.policy == p], bins=bins, alpha=0.55, label=p)
    ax.set_xscale("log")
    ax.axvline(1.0, color="k", ls="--", lw=0.8)
    ax.set_xlabel("final extrinsic error (mm)", fontsize=11)
    ax.set_ylabel("trials", fontsize=11)
    ax.legend(fontsize=9)
    fig.tight_layout()
    with atomic_path(paths["final_error_hist"]) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return paths


def _gif(results, out: Path) -> Path | None:
    from PIL import Image, ImageDraw

    rs = [r for r in results if r.frames]
    if not rs:
        return None
    r = next((x for x in rs if x.policy == "model"), rs[0])
    frames = []
    for k, img in enumerate(r.frames):
        im = Image.fromarray(img)
        scale = 360 / max(im.size)
        im = im.resize((int(im.size[0] * scale), int(im.size[1] * scale)))
        d = ImageDraw.Draw(im)
        d.rectangle([0, 0, im.size[0], 18], fill=(0, 0, 0))
        d.text((4, 3), f"{r.policy} trial {r.trial} iter {k}  error {r.errors_m[k] * 1e3:.2f} mm", fill=(255, 255, 255))
        frames.append(im)
    path = out / "trial.gif"
    with atomic_path(path) as tmp:
        frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:], duration=400, loop=0)
    return path


def data_uri(path: Path, mime: str) -> str:
    return f"data:{mime};base64," + base64.b64encode(path.read_bytes()).decode()


def _fmt(v, unit=""):
    if isinstance(v, float):
        if np.isnan(v):
            return "–"
        return f"{v:.3g}{unit}"
    return html.escape(str(v))


def write_report(results, summary: list[dict], out, meta: dict) -> Path:
    """Write every output into ``out``; returns the report.html path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "summary.json", summary)
    bd = breakdown(results)
    write_json(out / "breakdown.json", bd)
    write_json(out / "manifest.json", meta)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["trial", "policy", "iteration", "error_m", "rot_error_rad", "pred_norm_m", "converged", "lost"]
               + [f"factor_{k}" for k in sorted(results[0].factors)])
    for r in results:
        for k, e in enumerate(r.errors_m):
            pn = r.pred_norms_m[k] if k < len(r.pred_norms_m) else ""
            w.writerow([r.trial, r.policy, k, e, r.rot_errors_rad[k], pn, r.converged, r.lost]
                       + [r.factors[f] for f in sorted(results[0].factors)])
    write_text(out / "trials.csv", buf.getvalue())
    plots = _plots(results, out)
    gif = _gif(results, out)

    cols = [("policy", "policy", ""), ("trials", "trials", ""), ("median_images", "images", ""),
            ("median_final_error_mm", "median mm", ""), ("p95_final_error_mm", "p95 mm", ""),
            ("max_final_error_mm", "max mm", ""), ("median_final_rot_error_mrad", "rot mrad", ""),
            ("success_rate", "success", ""), ("false_stops", "false stops", ""), ("lost", "lost", ""),
            ("contradicted", "contradicted", ""),
            ("tag_misses", "tag misses", ""), ("tag_from_flat", "tag lit", ""), ("median_iterations", "iters", ""), ("diverged", "diverged", ""),
            ("median_wall_s", "wall s", "")]
    head = "".join(f"<th>{html.escape(t)}</th>" for _, t, _ in cols)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(row.get(c), u)}</td>" for c, _, u in cols) + "</tr>" for row in summary)
    paper = "<tr class='paper'>" + "".join(
        f"<td>{_fmt(PAPER_ROW[c], u) if c in PAPER_ROW else '–'}</td>" for c, _, u in cols) + "</tr>"
    bd_html = ""
    for f, table in bd.items():
        pols = list(dict.fromkeys(p for b in table.values() for p in b))
        rows = "".join(f"<tr><td>{html.escape(b)}</td>" + "".join(
            f"<td>{_fmt(v[p]['median_final_error_mm'], ' mm') if p in v else '–'} ({v[p]['trials'] if p in v else 0})</td>"
            for p in pols) + "</tr>" for b, v in table.items())
        bd_html += (f"<h3>{html.escape(f)}</h3><table><tr><th>bin</th>"
                    + "".join(f"<th>{html.escape(p)}</th>" for p in pols) + f"</tr>{rows}</table>")
    imgs = "".join(f"<figure><img alt='{k}' src='{data_uri(p, 'image/png')}'><figcaption>{k}</figcaption></figure>"
                   for k, p in plots.items())
    if gif:
        imgs += f"<figure><img alt='trial animation' src='{data_uri(gif, 'image/gif')}'><figcaption>one trial</figcaption></figure>"
    ev = meta.get("eval", {})
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>procam closed-loop report</title>
<style>body{{font-family:sans-serif;margin:24px auto;max-width:1150px;color:#222}}
table{{border-collapse:collapse;margin:8px 0 18px}} td,th{{border:1px solid #bbb;padding:3px 6px;font-size:13px;text-align:right}}
th{{background:#eee}} td:first-child{{text-align:left}} tr.paper td{{background:#f4f8ff;font-style:italic}}
figure{{margin:8px 0}} img{{max-width:100%;height:auto}}</style>
</head><body><h1>procam closed-loop evaluation</h1>
<p>{len({r.trial for r in results})} trials, renderer <b>{html.escape(str(ev.get('renderer')))}</b>, step α = {ev.get('alpha')} ({html.escape(str(ev.get('step_rule', 'constant')))}),
ε = {_fmt(1e3 * ev['eps_m']) if 'eps_m' in ev else '–'} mm, at most {ev.get('max_iters')} iterations, tag pose from
{html.escape(str(ev.get('tag_pose')))}. Final error: |p_believed − p_true| of the projector centre in the camera frame
(the paper's L2), in mm; rot: the rotation error (mrad). <b>success</b>: final error below
{_fmt(1e3 * ev['success_m']) if 'success_m' in ev else '–'} mm and not lost; <b>false stops</b>: the policy stopped
itself (|prediction| &lt; ε) while still at or above that; <b>lost</b>: the policy said it could not measure (no
highlight, failed decode) or the tag was not found; <b>tag misses</b>: trials whose tag the detector did not find;
<b>contradicted</b>: of the lost, trials a reading ended because it contradicted the loop's own last step
(EvalConfig.contradict_sigmas); <b>tag lit</b>: trials whose tag corners came from the projector's light alone
(EvalConfig.tag_frame, or where the ambient frame's disagreed: a lamp's reflection on a glossy tag).</p>
<h2>Summary</h2><table id="summary"><tr>{head}</tr>{body}{paper}</table>
<h2>Plots</h2>{imgs}
<h2>Robustness by domain factor (median final error, trials)</h2>{bd_html}
</body></html>"""
    write_text(out / "report.html", page)
    return out / "report.html"
