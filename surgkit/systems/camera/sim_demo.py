"""The closed-loop step of ``make demo``: a few seconds of synthetic tool motion, every camera controller."""
from __future__ import annotations

from pathlib import Path
from typing import Any


def _learned_checkpoints(ckpt: Path) -> dict[str, Path]:
    """The newest dense and gru run under the demo's checkpoint folder, if the camera step made them."""
    from surgkit.models.checkpoint import load

    found: dict[str, tuple[float, Path]] = {}
    for p in sorted(Path(ckpt).rglob("model.pt")):
        try:
            name = load(p).get("model")
        except Exception:
            continue
        if name in ("dense", "gru") and (name not in found or p.stat().st_mtime > found[name][0]):
            found[name] = (p.stat().st_mtime, p.parent)
    return {k: v[1] for k, v in found.items()}


def demo_step(out: Path, ckpt: Path, seed: int) -> dict[str, Any]:
    """static, autocamera, scan (+ dense/gru when their demo checkpoints exist) on 8 s of synthetic motion."""
    from surgkit.data.format import open_file
    from surgkit.systems.camera.synth import generate
    from surgkit.systems.camera.closed_loop import build_controller, run_camera_check
    from surgkit.sim.config import SceneConfig
    from surgkit.sim.loop import CameraSim

    out = Path(out)
    data = out / "closed_loop_motion.h5"
    generate(data, minutes=0.25, seed=seed, episode_seconds=15.0, force=True)
    eid = open_file(data).episode_ids()[0]
    sim = CameraSim(SceneConfig())
    ckpts = _learned_checkpoints(ckpt)
    names = ["static", "autocamera", "scan"] + [n for n in ("dense", "gru") if n in ckpts]
    summary: dict[str, Any] = {"episode": eid, "seconds": 8.0}
    results: dict[str, Any] = {}
    for name in names:
        video = out / "closed_loop_autocamera.mp4" if name == "autocamera" else None
        r = run_camera_check(name, data, episodes=[eid], seconds=8.0, checkpoint=ckpts.get(name),
                             policy=build_controller(name, ckpts.get(name)), sim=sim, seed=seed,
                             video=video, video_size=(160, 120), force=True)
        results[name] = r
        t = results.get("autocamera")
        vs = "" if t is None or name == "autocamera" else (
            f" (x{r['mean_tool_offset_px'] / t['mean_tool_offset_px']:.2f} offset, "
            f"x{r['ecm_path_m'] / t['ecm_path_m']:.2f} path of the autocamera's)" if t["ecm_path_m"] > 0 else "")
        summary[name] = (f"any {100 * r['frac_any_tool_in_view']:.1f}% both {100 * r['frac_both_tools_in_view']:.1f}% "
                         f"blind {r['blind_frames']} path {r['ecm_path_m']:.3f} m offset {r['mean_tool_offset_px']:.0f} px "
                         f"(p95 {r['p95_tool_offset_px']:.0f}){vs} {r['realtime_factor']:.1f}x real time")
    summary["video"] = str(out / "closed_loop_autocamera.mp4")
    import json

    from surgkit.core.fileio import write_text_atomic

    js = out / "closed_loop.json"
    write_text_atomic(js, json.dumps(results, indent=2, default=float) + "\n")
    summary["json"] = str(js)
    missing = [n for n in ("dense", "gru") if n not in ckpts]
    if missing:
        summary["skipped"] = f"{', '.join(missing)}: no demo checkpoint under {ckpt}"
    return summary
