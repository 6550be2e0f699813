"""The targets of issue 14 (2-core CPU) and the paper's GTX 1080 + TensorRT split shown beside ours."""
from __future__ import annotations

TARGETS = {
    "step_ms": 0.5,  # one avatar, one frame, default body: at most
    "batched_frames_per_s": 30_000.0,  # avatar-frames per second with many avatars at once: at least
    "fit_frames_per_s": 50.0,
    "sim_frames_per_s": 250.0,
}
PAPER_MS = {"pose_encoder_ms": 0.6, "regressor_ms": 1.9, "decoder_ms": 2.3, "total_ms": 4.8}


def target(value, goal, better: str, unit: str) -> dict:
    """A number beside its target: {"value", "target", "unit", "better", "met"} (met None if value is None)."""
    if value is None or goal is None:
        met = None
    else:
        met = bool(value <= goal) if better == "lower" else bool(value >= goal)
    return {"value": None if value is None else float(value), "target": goal, "unit": unit, "better": better,
            "met": met}
