"""The service part of ``gsdt bench``'s tables, from the report's ``service`` dict (``run_service_bench``)."""

from __future__ import annotations

from typing import Any


def format_service_report(service: dict[str, Any]) -> list[str]:
    """The lines ``gsdt bench`` prints for its service part: a row per (transport, streams) and variant with
    throughput, latency percentiles and memory, then the server's step and CPU per frame, and each variant's
    ratios to the in-process figures."""
    lines: list[str] = []
    w, h = service["input"]
    lines.append("")
    lines.append(f"service end to end: light {w}x{h}, uvicorn on 127.0.0.1 (subprocess), JPEG frames, "
                 f"rest/ws: each stream waits for its result before the next frame, ws-wN / rest-wN: N frames ahead; "
                 f"timed after "
                 f"{service.get('warmup_frames', 0)} untimed frames")
    names = list(service["variants"])
    lines.append(f"  {'transport streams':20s}" + "".join(
        f"{'|':>2s} {n:>10s}: {'fps':>6s} {'p50':>7s} {'p95':>7s} {'p99':>7s} {'min/max fps':>12s} "
        f"{'RSS MiB':>8s} {'/sess':>6s}" for n in names))
    runs = {n: {(r["transport"], r["streams"]): r for r in service["variants"][n]["runs"]} for n in names}
    for key in runs[names[0]]:
        cells = ""
        for n in names:
            r = runs[n].get(key)
            if r is None:
                continue
            cells += (f"{'|':>2s} {'':>10s}  {r['throughput_fps']:6.2f} {r['p50_ms']:7.0f} {r['p95_ms']:7.0f} "
                      f"{r['p99_ms']:7.0f} {r['per_stream_fps_min']:5.2f}/{r['per_stream_fps_max']:<6.2f} "
                      f"{r['rss_peak_mb']:8.0f} {r['rss_per_session_mb']:6.1f}")
            if r["errors"]:
                cells += f" ({r['errors']} errors)"
        lines.append(f"  {key[0]:>9s} {key[1]:>10d}" + cells)
    lines.append(
        "  server-side step (engine + JPEG decode, from the responses) and the rest of the round trip, ms; CPU "
        "ms per frame of the server and of the clients (this process):"
    )
    for key in runs[names[0]]:
        cells = "".join(f"   {n}: step {runs[n][key]['server_step_ms']:7.1f} + overhead "
                        f"{runs[n][key]['overhead_ms']:7.1f}, CPU {runs[n][key].get('server_cpu_ms', 0.0):6.1f}"
                        f" / {runs[n][key].get('client_cpu_ms', 0.0):5.1f}" for n in names if key in runs[n])
        lines.append(f"  {key[0]:>9s} {key[1]:>10d}" + cells)
    for n in names:
        res = service["variants"][n]
        ratio = ", ".join(f"{t}: {v:.2f}" for t, v in res.get("one_stream_vs_inprocess", {}).items())
        ratio2 = ", ".join(f"{t}: {v:.2f}" for t, v in res.get("one_stream_vs_server_step", {}).items())
        lines.append(f"  {n}: idle server RSS {res['rss_idle_mb']:.0f} MiB, peak (VmHWM) {res['rss_hwm_mb']:.0f} "
                     f"MiB, start-up + warm-up {res['startup_s']:.1f} s; one stream frames/s over the "
                     f"model-only in-process step: {ratio or 'n/a'}; over the server's own step in the same "
                     f"run: {ratio2 or 'n/a'}")
        track = service.get("inprocess_track", {}).get(n)
        if track:
            ratio3 = ", ".join(f"{k}: {v:.2f}" for k, v in res.get("vs_inprocess_track", {}).items())
            rounds = ", ".join(f"{x:.1f}" for x in track.get("round_fps", []))
            lines.append(f"  {n}: in-process, as gsdt track runs a stream (decode + step, the service's input "
                         f"size policy): "
                         f"{track['fps']:.2f} frames/s over {track['frames']} frames after {track['warmup']} "
                         f"(input {track['input_size'][0]}x{track['input_size'][1]}; rounds between the "
                         f"service's: {rounds}; CPU {track.get('cpu_ms_per_frame', 0.0):.1f} ms per frame); "
                         f"service frames/s in all over the rounds around each run: "
                         f"{ratio3 or 'n/a'}")
    return lines
