"""surgkit bench video."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer



def bench_video_cmd(
    video: Path = typer.Argument(..., help="Video file to ingest (e.g. a JIGSAWS capture .avi)."),
    clip_frac: float = typer.Option(0.1, "--clip-frac", help="Length of the short clip, as a fraction of the video, for the peak-RSS comparison."),
    size: Optional[str] = typer.Option(None, "--size", help="Resize to WxH while ingesting (re-encodes; default: keep the size)."),
    samples: int = typer.Option(200, "--samples", min=0, help="Random frame reads to time and check (0: every frame once, in random order)."),
    reencode: Optional[str] = typer.Option(None, "--reencode", help="Store re-encoded with this codec (h264, hevc, av1, ffv1) instead of the source's bytes."),
    crf: Optional[int] = typer.Option(None, "--crf", min=0, max=63, help="Constant rate factor of --reencode."),
    gop: Optional[int] = typer.Option(None, "--gop", min=1, help="Keyframe interval of --reencode in frames."),
    no_rss: bool = typer.Option(False, "--no-rss", help="Skip the peak-RSS subprocesses (full video vs clip)."),
    json_out: Optional[Path] = typer.Option(None, "--json-out", help="Write the results as JSON here (default: stdout)."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing --json-out."),
) -> None:
    """Video ingest and decode frames/s, random frame access ms, stored size and fidelity, and peak RSS full vs clip."""
    from surgkit.bench.video import bench_video
    from surgkit.cli._common import write_json

    if json_out is not None and str(json_out) != "-":
        from surgkit.core.fileio import check_output

        check_output(json_out, force)  # refuse before the (long) benchmark, not after it
    r = bench_video(video, clip_frac=clip_frac, size=size, samples=samples, reencode=reencode, crf=crf, gop=gop,
                    rss=not no_rss)
    write_json(r, json_out, force=force)
    if json_out is not None:
        ra = r["random_access_ms"]
        rss = (f"; peak RSS full {r['rss']['full']['peak_rss_mb']:g} MB vs {r['rss']['clip']['frames']}-frame clip "
               f"{r['rss']['clip']['peak_rss_mb']:g} MB (ratio {r['rss_ratio_full_vs_clip']:.2f})" if r["rss"] else "")
        typer.echo(f"{r['frames']} frames: ingest {r['ingest_fps']:g} frames/s vs bare decode "
                   f"{r['bare_decode_fps']:g} frames/s ({r['ingest_vs_bare']:.3f}x); stored video "
                   f"{r['h5_vs_source_bytes']:.3f}x the source's bytes ({r['stored_as']}); sequential decode "
                   f"{r['sequential_decode_fps']:g} frames/s; random frame median {ra['median']:g} ms, p95 "
                   f"{ra['p95']:g} ms (n={ra['n']}); {r['frames_bit_equal']}/{r['frames_compared']} frames "
                   f"bit-equal to PyAV on the source; OpenCV vs PyAV mean abs diff "
                   f"{r['opencv_vs_pyav_mad_mean']} grey levels{rss}")
