"""The model-only part of ``gsdt bench``'s tables, from the report's dict (``gsdt_core.bench.run``)."""

from __future__ import annotations

from typing import Any


def _fmt(v: float, digits: int = 1) -> str:
    return f"{v:.{digits}f}"


def format_model_report(report: dict[str, Any]) -> list[str]:
    """The lines ``gsdt bench`` prints for the model-only part of ``report`` (``run_model_bench``): the peak, the
    decoders, and a table per configuration, the fp32 eager baseline column first and the speed-up of the last
    variant over it."""
    lines = [
        f"{report.get('peak_dtype', 'bf16')} matmul peak (2048x2048, {report.get('device', 'cpu')}, "
        f"{report['threads']} threads): {report['peak_gflops']:.0f} GFLOP/s "
        f"(the faster of torch.mm and oneDNN's packed product, the best of the measurements before/after the "
        f"model runs: "
        f"{', '.join(f'{x:.0f}' for x in report.get('peak_gflops_start_end', [report['peak_gflops']]))}); "
        f"fp32: {report['peak_fp32_gflops']:.0f} GFLOP/s; fast bf16 CPU: {report['cpu_fast_bf16']}; "
        f"torch {report['torch']}",
    ]
    decoders = report.get("image_decoders")
    if decoders:
        lines.append("JPEG decode of the 640x480 TUD frames, one thread: " + ", ".join(
            f"{n} {d['ms_per_frame']:.2f} ms (max |diff| vs cv2 {d['max_abs_diff_vs_cv2']:.0f})"
            for n, d in decoders.items()))
    for name, entry in report["configs"].items():
        vs = entry["variants"]
        names = list(vs)
        w, h = entry["input"]
        lines.append("")
        lines.append(f"model only: {name} {w}x{h} ({entry['weights']}), {vs[names[0]]['frames']} timed frames, "
                     f"{vs[names[-1]]['mean_tracks']:.1f} tracks/frame")
        header = f"  {'':28s}" + "".join(f"{vs[n]['variant']:>16s}" for n in names) + f"{'speed-up':>10s}"
        lines.append(header)

        def row(label: str, values: list[float], digits: int = 1, ratio: bool = True, inverse: bool = False) -> None:
            cells = "".join(f"{_fmt(v, digits):>16s}" for v in values)
            extra = ""
            if ratio and len(values) > 1 and values[0] > 0 and values[-1] > 0:
                extra = f"{(values[0] / values[-1] if inverse else values[-1] / values[0]):>9.2f}x"
            lines.append(f"  {label:28s}{cells}{extra}")

        row("frames/s" + (f" (in all, {report['batch']} streams)" if report.get("batch", 1) > 1 else ""),
            [vs[n]["model_fps"] for n in names], 2)
        if report.get("batch", 1) > 1:
            row("  frames/s per stream", [vs[n]["extra"]["fps_per_stream"] for n in names], 2)
        row("ms/frame", [vs[n]["ms_per_frame"] for n in names], 1, inverse=True)
        for stage in ("image_decode", "letterbox", "backbone", "graph_gnn", "heads_decode", "association",
                      "node_cache", "network"):
            row(f"  {stage} ms", [vs[n]["stage_ms"][stage] for n in names], 1, inverse=True)
        row("GFLOP/frame computed", [vs[n]["gflop_per_frame"] for n in names], 1, ratio=False)
        row("GFLOP/s achieved", [vs[n]["achieved_gflops"] for n in names], 0)
        row(f"fraction of {report.get('peak_dtype', 'bf16')} peak", [vs[n]["fraction_of_peak"] for n in names], 3)
        row("  network alone", [vs[n]["extra"]["network_fraction_of_peak"] for n in names], 3)
        if "state_bytes_per_session" in entry:
            lines.append(f"  serialised session state: {entry['state_bytes_per_session']} bytes")
    if "model_peak_rss_mb" in report:
        lines.append(f"\nbenchmark process peak RSS (model-only part): {report['model_peak_rss_mb']:.0f} MiB")
    return lines
