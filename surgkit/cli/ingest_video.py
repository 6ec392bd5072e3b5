"""surgkit ingest video."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer



def ingest_video(
    videos: List[Path] = typer.Argument(..., help="Video file(s); several files are consecutive segments "
                                                  "of one recording, read in the order given."),
    into: Path = typer.Option(..., "--into", help="Existing surgkit HDF5 file to add the video to (modified atomically)."),
    episode: str = typer.Option(..., "--episode", help="Episode id in that file; its time_s is the clock the frames are aligned to."),
    camera: str = typer.Option("left", "--camera", help="Camera name, stored as images/<camera> (left or right for stereo endoscopes)."),
    stride: int = typer.Option(1, "--stride", min=1, help="Keep every K-th frame (re-encodes; frame times keep the full-rate clock)."),
    size: Optional[str] = typer.Option(None, "--size", help="Resize frames to WxH pixels, e.g. 320x240 (re-encodes; default: keep the video's size)."),
    offset: float = typer.Option(0.0, "--offset", help="Seconds from the first kinematics row to the first video frame."),
    max_mismatch: float = typer.Option(1.0, "--max-mismatch", help="Warn when the video's end and the kinematics' end differ by more than this many seconds."),
    reencode: Optional[str] = typer.Option(None, "--reencode", help="Re-encode with this codec: h264 (libx264), hevc, av1 (SVT-AV1) or ffv1 (lossless). Default: store the source's stream as it is (h264 when --stride or --size is given)."),
    crf: Optional[int] = typer.Option(None, "--crf", min=0, max=63, help="Constant rate factor of the re-encode (lower is better and larger; default h264 18, hevc 20, av1 30)."),
    gop: Optional[int] = typer.Option(None, "--gop", min=1, help="Keyframe interval of the re-encode in frames (default 30): shorter seeks faster and costs bytes."),
    level: int = typer.Option(1, "--level", min=0, max=9, help="Unused: the video is stored encoded, not as gzipped frames (kept so old command lines run)."),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, help="Encoder threads of a re-encode (default: the codec's choice)."),
    json_out: Optional[Path] = typer.Option(None, "--json-out", help="Write the alignment summary as JSON here ('-' for stdout)."),
    force: bool = typer.Option(False, "--force", help="Replace images/<camera> if the episode already has it."),
) -> None:
    """Add endoscope video to an episode as encoded video, with a frame->time map and the frame index into the kinematics."""
    from surgkit.core.parsing import parse_size
    from surgkit.data.readers.video import add_video
    from surgkit.cli._common import write_json

    s = add_video(into, episode, videos, camera=camera, stride=stride, size_wh=parse_size(size), offset_s=offset,
                  max_mismatch_s=max_mismatch, level=level, force=force, threads=threads, reencode=reencode,
                  crf=crf, gop=gop)
    if json_out is not None:
        write_json(s, json_out)
    if json_out is None or str(json_out) != "-":
        typer.echo(f"{into}: episodes/{episode}/images/{camera}: {s['stored_frames']} frames "
                   f"{s['stored_size_hw'][1]}x{s['stored_size_hw'][0]} from {s['video_frames']} at {s['fps']:g} fps, "
                   f"{s['compression']}, {s['video_bytes']} bytes (source {s['source_bytes']}); "
                   f"{s['kinematics_rows']} kinematics rows; offset {s['align_offset_s']:g} s; "
                   f"mismatch {s['mismatch_s']:+.3f} s ({s['mismatch_frames']:+d} frames); "
                   f"{s['video_frames_without_kinematics']} frames without kinematics")
