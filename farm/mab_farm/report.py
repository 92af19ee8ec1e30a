"""The run's report: JSON (one entry per take) and a one-page HTML summary with an inline SVG
plot of the bone-length deviation per take."""

import html
import os
import platform
import time

from .task import _write_json_atomic


def _deviation(e):
    bones = e.get("bone_lengths") or []
    if not bones:
        return None
    means = [b.get("mean_mm") or 0.0 for b in bones]
    maxes = [b.get("max_mm") or 0.0 for b in bones]
    worst = max(range(len(bones)), key=lambda i: maxes[i])
    return {"mean_mm": sum(means) / len(means), "max_mm": maxes[worst],
            "worst_bone": bones[worst].get("bone")}


def build_report(args, tools, entries, cluster, t_start, interrupted):
    for e in entries:
        dev = _deviation(e)
        if dev:
            e["deviation"] = dev
    summary = {
        "takes": len(entries),
        "ok": sum(1 for e in entries if e["status"] == "ok"),
        "skipped": sum(1 for e in entries if e["status"] == "skipped"),
        "failed": sum(1 for e in entries if e["status"] == "failed"),
        "interrupted": sum(1 for e in entries if e["status"] == "interrupted"),
    }
    return {
        "tool": "mab-farm",
        "started": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(t_start)),
        "seconds": time.time() - t_start,
        "host": platform.node(),
        "input_dir": os.path.abspath(args.input_dir),
        "out_dir": os.path.abspath(args.out),
        "method": args.method,
        "detect": bool(args.detect),
        "ranges_dir": os.path.abspath(args.ranges_dir) if args.ranges_dir else None,
        "model": os.path.abspath(args.model) if args.model else None,
        "mab": tools["mab"],
        "blender": tools["blender"],
        "libmab": tools["libmab"],
        "cluster": cluster,
        "interrupted": interrupted,
        "summary": summary,
        "all_ok": summary["failed"] == 0 and summary["interrupted"] == 0,
        "takes": entries,
    }


def write_json(doc, path):
    _write_json_atomic(path, doc)


_COLOURS = {"ok": "#2a7f3f", "skipped": "#6b8fb3", "failed": "#c0392b",
            "interrupted": "#d68910"}


def _svg_deviation(entries):
    """One row per take: a bar to the worst bone's max deviation, a tick at the mean; takes
    with no bone filled, and failed ones, say so in their row."""
    if not entries:
        return ""
    label_w, bar_w, row_h, top = 230, 480, 18, 30
    devs = [e["deviation"]["max_mm"] for e in entries if e.get("deviation")]
    top_mm = max(devs) if devs and max(devs) > 0 else 1.0
    height = top + row_h * len(entries) + 30
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{label_w + bar_w + 260}" '
             f'height="{height}" font-family="sans-serif" font-size="12">',
             '<rect width="100%" height="100%" fill="white"/>',
             f'<text x="{label_w}" y="16">bone-length deviation per take, mm '
             f'(bar: the worst bone\'s max; tick: the mean over filled bones)</text>']
    for k in range(0, 5):
        x = label_w + bar_w * k / 4
        parts.append(f'<line x1="{x:.1f}" y1="{top - 4}" x2="{x:.1f}" '
                     f'y2="{height - 26}" stroke="#ddd"/>'
                     f'<text x="{x:.1f}" y="{height - 10}" text-anchor="middle">'
                     f'{top_mm * k / 4:.1f}</text>')
    for i, e in enumerate(entries):
        y = top + i * row_h
        d = e.get("deviation")
        colour = _COLOURS.get(e["status"], "#888")
        label = (f'<text x="{label_w - 6}" y="{y + 12}" text-anchor="end">'
                 f'{html.escape(e["rel"][-34:])}</text>')
        if e["status"] in ("failed", "interrupted"):
            why = html.escape(str(e.get("error") or e["status"])[-90:])
            parts.append(f'<g><title>{html.escape(str(e.get("error")))}</title>{label}'
                         f'<text x="{label_w + 4}" y="{y + 12}" fill="{colour}">'
                         f'{e["status"].upper()}: {why}</text></g>')
            continue
        if not d:
            parts.append(f'<g>{label}<text x="{label_w + 4}" y="{y + 12}" fill="#888">'
                         f'no bone with a length filled ({len(e.get("ranges") or [])} '
                         f'ranges)</text></g>')
            continue
        w = bar_w * d["max_mm"] / top_mm
        xm = label_w + bar_w * d["mean_mm"] / top_mm
        title = html.escape(f"{e['rel']}: max {d['max_mm']:.2f} mm ({d['worst_bone']}), "
                            f"mean {d['mean_mm']:.2f} mm")
        parts.append(
            f'<g><title>{title}</title>{label}'
            f'<rect x="{label_w}" y="{y + 2}" width="{w:.1f}" height="{row_h - 5}" '
            f'fill="{colour}" opacity="0.75"/>'
            f'<line x1="{xm:.1f}" y1="{y}" x2="{xm:.1f}" y2="{y + row_h - 1}" '
            f'stroke="black" stroke-width="2"/>'
            f'<text x="{label_w + w + 4:.1f}" y="{y + 12}">{d["max_mm"]:.1f} '
            f'{html.escape(str(d["worst_bone"]))}</text></g>')
    parts.append("</svg>")
    return "\n".join(parts)


def write_html(doc, path):
    s = doc["summary"]
    entries = doc["takes"]
    head = ("ALL TAKES OK" if doc["all_ok"]
            else f"{s['failed']} FAILED" + (", interrupted" if doc["interrupted"] else ""))
    rows = []
    for e in entries:
        d = e.get("deviation") or {}
        err = e.get("error") or e.get("reason") or ""
        rows.append(
            "<tr>" + "".join(f"<td>{html.escape(str(v))}</td>" for v in (
                e["rel"], e["status"], e.get("method", ""), len(e.get("ranges") or []),
                e.get("frames_filled", ""),
                f"{d['mean_mm']:.2f}" if d else "", f"{d['max_mm']:.2f}" if d else "",
                d.get("worst_bone", ""),
                f"{e['seconds']:.2f}" if e.get("seconds") is not None else "",
                e.get("worker") or "", e.get("attempts", ""), err))
            + "</tr>")
    cluster = doc.get("cluster") or {}
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>mab farm: {html.escape(doc['input_dir'])}</title>
<style>
body {{ font-family: sans-serif; margin: 2em; }}
table {{ border-collapse: collapse; font-size: 13px; }}
td, th {{ border: 1px solid #ccc; padding: 3px 6px; text-align: left; }}
.ok {{ color: #2a7f3f; }} .bad {{ color: #c0392b; }}
</style></head><body>
<h1 class="{'ok' if doc['all_ok'] else 'bad'}">{html.escape(head)}</h1>
<p>{s['takes']} takes from <code>{html.escape(doc['input_dir'])}</code> to
<code>{html.escape(doc['out_dir'])}</code>: {s['ok']} repaired, {s['skipped']} already done,
{s['failed']} failed{', ' + str(s['interrupted']) + ' interrupted' if s['interrupted'] else ''}.
Method {html.escape(doc['method'])}, {'detected ranges' if doc['detect'] else 'ranges from '
+ html.escape(str(doc['ranges_dir']))}; {doc['seconds']:.1f} s, started {doc['started']} on
{html.escape(doc['host'])}; scheduler {html.escape(str(cluster.get('scheduler', '-')))}.</p>
{_svg_deviation(entries)}
<h2>Takes</h2>
<table><tr><th>take</th><th>status</th><th>method</th><th>ranges</th><th>frames filled</th>
<th>mean dev. mm</th><th>max dev. mm</th><th>worst bone</th><th>seconds</th><th>worker</th>
<th>attempts</th><th>error</th></tr>
{chr(10).join(rows)}
</table>
</body></html>
"""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(page)
    os.replace(tmp, path)
