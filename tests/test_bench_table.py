"""keyservo bench's tables: the sweep has a row per run and camera rate, with that rate's own latency."""

from __future__ import annotations

from keyservo.rig.bench import SWEEP_LADDER, format_sweep, format_table


def _lat(e2e: float) -> dict:
    return {"camera": {"p50": 9.0, "p95": 10.0}, "detect": {"p50": e2e - 12.0, "p95": e2e - 10.0},
            "track": {"p50": 2.0, "p95": 3.0}, "servo": {"p50": 1.0, "p95": 2.0},
            "end_to_end": {"p50": e2e, "p95": e2e + 4.0}}


def _run(runtime: str, e2es: list[float]) -> dict:
    ladder = [{"rate_hz": rate, "camera_fps": rate, "delivered_pct": 100.0, "sustained": True,
               "latency_ms": _lat(e2e)} for rate, e2e in zip(SWEEP_LADDER, e2es)]
    return {"profile": "panda-3j5kp", "detector": "learned", "inpaint": "off", "runtime": runtime, "model": "default",
            "occluder": "none", "rate_hz": 10.0, "frames": 200, "dropped_frames": 0, "latency_ms": _lat(e2es[0]),
            "end_to_end_first_third_ms": e2es[0], "end_to_end_last_third_ms": e2es[0], "ladder": ladder,
            "max_fps": SWEEP_LADDER[len(e2es) - 1]}


def _inpainted(run: dict) -> dict:
    for lat in (run["latency_ms"], *(row["latency_ms"] for row in run["ladder"])):
        lat["inpaint"] = {"p50": 15.0, "p95": 18.0}
    return {**run, "inpaint": "on"}


def test_the_sweep_has_a_row_per_rate_with_its_own_latency():
    table = format_sweep({"profile": "panda-3j5kp", "detector": "learned",
                          "runs": [_run("torch", [41.0, 37.0, 35.0]), _run("default", [29.5, 25.5]),
                                   _inpainted(_run("default", [45.0, 40.0, 39.0]))]})
    header = next(line for line in table.splitlines() if line.startswith("| runtime"))
    assert header.split(" | ")[3:-1] == ["camera", "inpaint", "detect", "track", "servo", "end_to_end"]  # chain order
    rows = [line for line in table.splitlines() if line.startswith("| torch") or line.startswith("| default")]
    assert len(rows) == 3 * len(SWEEP_LADDER)
    assert rows[0].split(" | ")[4] == "–" and rows[6].split(" | ")[4] == "15.0/18.0"   # not in the chain / in it
    assert rows[1].startswith("| torch | off | 20 |") and "37.0/41.0" in rows[1]   # that step's end to end
    assert "25.5/29.5" in rows[4] and rows[4].endswith("| 100.0 |")
    assert rows[5].startswith("| default | off | 30 |") and rows[5].count("| - ") == 7   # not reached


def test_the_plain_table_quotes_each_ladder_steps_end_to_end():
    lines = format_table(_run("default", [29.5, 25.5])).splitlines()
    assert any(line.split()[:4] == ["20", "20.0", "100.0", "25.50"] for line in lines)
