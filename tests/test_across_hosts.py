"""The rig spread over hosts (network namespaces, ``tests/netns.py``), with faults between them.

Real processes, each a Zenoh client with ``keyservo up``'s own arguments (panda-3j5kp, the learned detector,
``--inpaint on``: inpaint ``--policy always``, detect ``--backend learned --input inpaint``, camera
``--no-markers``), real MuJoCo renders and the committed weights.

The first rig has one router (in the camera host) and the delay proxies between it and the perception host
(20 ms one way, 5 ms jitter); its tests run in order on the same processes:

1. the loop converges through the delay;
2. the perception host's link cut mid-motion: robot_sim stops the arm by its watchdog (0.25 s after the last
   command, read from ``robot/state``), the servo reports the stale input on ``servo/status``; the link back,
   the loop resumes and converges with every process the same;
3. the inpainter's link alone cut: detect falls back to raw frames within 0.5 s of the last inpainted frame,
   and resumes on inpainted frames when the link is back.

The second rig is the router mesh: a router per site (``keyservo router --connect``), the robot and camera
hosts on one, the perception host on the other, the loop converging through both; then

4. the link between the sites limited to 20 Mbit/s each way (tbf): frames are dropped, not queued (latency
   capture -> detect stays bounded), and the loop still converges.

The limit is on the mesh, not on the single router's perception link, because there every frame would
cross it three times (camera -> inpaint, inpaint -> router, router -> detect, and detect's raw fallback
subscription a fourth): 20 Mbit/s is 3.6 frames/s of 480x480 bgr8, which measured 1.4 detections/s, nearly
all on raw frames, and no convergence in 40 s. Through a perception-site router a frame crosses once.
Figures are printed (``-s``); the bounds are loose for a loaded 2-core machine, but each can fail.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import time

import numpy as np
import pytest

from common import keys
from common.messages import JointCommand, JointState, Keypoints
from tests import netns

SKIP = netns.unavailable()
pytestmark = pytest.mark.skipif(SKIP is not None, reason=SKIP or "")

PROFILE = "panda-3j5kp"
DELAY_MS, JITTER_MS = 20.0, 5.0
WATCHDOG_S = 0.25          # robot_sim's rule (docs/protocol.md, Safety rules)
STATE_SLACK_S = 0.20       # a robot/state period (10 ms) plus scheduling on a loaded 2-core machine
STALE_S = 0.5              # the servo's --stale-s
FALLBACK_S = 0.5           # detect's --fallback-s
CONVERGE_TIMEOUT_S = 30.0
STILL = 1e-3
# A deployment over a slow link needs two Zenoh settings, and the mesh rig loads them in every process
# (--zenoh-config). Linux grows a TCP socket's send buffer to 4 MB (net.ipv4.tcp_wmem), 1.6 s of frames at
# 20 Mbit/s queued in the kernel before Zenoh sees a full queue (measured, default config, single router:
# capture -> detect p50 3.3 s); so the buffer is capped. A capped buffer alone lets no frame through (each
# 64 KB fragment must find room within max_wait_before_drop_fragments, 50 ms, and a fragment takes 52 ms at
# 10 Mbit/s: nothing reached detect in 45 s); so large puts go "block_first" at a low priority, as Zenoh
# advises for images on a congested link: one frame is sent whole while the others are dropped, and small
# messages (keypoints, commands, status) pass ahead of it.
ZENOH_SLOW_LINK = {
    "transport": {"link": {"tcp": {"so_sndbuf": 65536}}},
    "qos": {"network": [{"messages": ["put"], "payload_size": "4096..",
                         "overwrite": {"congestion_control": "block_first", "priority": "data_low"}}]},
}


def _settings():
    from keyservo.rig.up import UpSettings

    return UpSettings(profile=PROFILE, detector="learned", inpaint="on", camera_hz=10.0, seed=1)


def _p(values, q: float) -> float:
    return float(np.percentile(values, q))


def _detections(rig: netns.Rig, after_ns: int = 0) -> list[Keypoints]:
    return [kp for kp in (Keypoints.decode(p) for _, p in rig.observer.get(keys.DETECT_KEYPOINTS))
            if kp.stamps.get("detect", 0) > after_ns]


LINK_FPS = 20e6 / 8 / (480 * 480 * 3)    # 480x480 bgr8 frames a 20 Mbit/s link can carry each second


def _latency_ms(dets: list[Keypoints]) -> list[float]:
    return [(k.stamps["detect"] - k.stamps["capture"]) / 1e6 for k in dets if "capture" in k.stamps]


def _truth_error(rig: netns.Rig, goal) -> float:
    """‖truth − goal truth‖ over the control keypoints, from the newest camera/truth (px)."""
    from common.profiles import get_profile

    ctrl = list(get_profile(PROFILE).control)
    last = Keypoints.decode(rig.observer.get(keys.CAMERA_TRUTH)[-1][1])
    return float(np.linalg.norm(last.xy[ctrl] - goal.truth[ctrl]))


def test_the_harness_kills_its_processes_and_deletes_its_namespaces_when_a_test_fails(tmp_path) -> None:
    with pytest.raises(RuntimeError, match="a failing test"):
        with netns.Hosts(log_dir=tmp_path) as hosts:
            names = list(hosts.ns.values())
            sleeper = hosts.start("robot", "sleeper", [sys.executable, "-c", "import time; time.sleep(120)"])
            assert sleeper.running
            raise RuntimeError("a failing test")
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()
    assert not set(names) & set(listed), "namespaces left behind"
    assert sleeper.popen.poll() is not None, "a process outlived its harness"


_open: list[netns.Hosts] = []   # one rig at a time on a 2-core machine: the mesh closes the first rig


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    with netns.Hosts(log_dir=tmp_path_factory.mktemp("across")) as hosts:
        _open.append(hosts)
        r = netns.Rig(hosts, _settings(), delay_ms=DELAY_MS, jitter_ms=JITTER_MS)
        try:
            yield r.start()
        finally:
            r.close()
            _open.remove(hosts)


def test_the_hosts_are_namespaces_with_loopback_down_and_127_addresses_only(rig) -> None:
    hosts = rig.hosts
    for host, ns in hosts.ns.items():
        assert hosts.lo_state(host) == "DOWN", f"lo is up in {host}"
        addrs = subprocess.run(["ip", "-n", ns, "-4", "-o", "addr", "show"], capture_output=True, text=True).stdout
        inet = [w for line in addrs.splitlines() for i, w in enumerate(line.split()) if line.split()[i - 1] == "inet"]
        assert inet and all(a.startswith("127.") for a in inet), f"{host}: {inet}"
    # with lo down a process cannot reach its own namespace's address: every connection here crosses a veth
    probe = ("import socket\nl = socket.create_server(({a!r}, 0))\nc = socket.socket()\nc.settimeout(1.5)\n"
             "print(c.connect_ex(({a!r}, l.getsockname()[1])))")
    me = hosts.addr("robot", "camera")
    out = subprocess.run(["ip", "netns", "exec", hosts.ns["robot"], sys.executable, "-c", probe.format(a=me)],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and out.stdout.strip() != "0", f"a connection to its own address: {out}"


def test_the_loop_converges_with_20ms_delay_and_5ms_jitter_to_the_perception_host(rig) -> None:
    t0 = time.time_ns()
    goal = rig.set_goal(1)
    t_goal = time.time_ns()
    settled = rig.wait_converged(t_goal, CONVERGE_TIMEOUT_S + 10)   # the first goal also excites Ĵ
    dets = _detections(rig, t_goal)             # the run to the goal (a rig just started warms up before)
    lat = _latency_ms(dets)
    inpainted = np.mean(["inpaint" in k.stamps for k in dets]) if dets else 0.0
    print(f"\n[delay {DELAY_MS:g}±{JITTER_MS:g} ms] goal set in {(t_goal - t0) / 1e9:.1f} s; converged "
          f"{settled} s after it; capture->detect p50 {_p(lat, 50):.0f} p95 {_p(lat, 95):.0f} ms; "
          f"{100 * inpainted:.0f} % of {len(dets)} detections on inpainted frames")
    assert settled is not None, f"no converged stretch of 1 s within {CONVERGE_TIMEOUT_S + 10:g} s"
    assert inpainted >= 0.75, "detect was not reading the inpainter's frames"
    truth_px = _truth_error(rig, goal)
    print(f"  true control keypoints {truth_px:.2f} px from the goal's")
    assert truth_px <= 10.0, f"the arm stopped {truth_px:.1f} px (truth) from the goal"


def test_a_cut_perception_link_stops_the_arm_by_the_watchdog_and_the_loop_resumes(rig) -> None:
    pids = {name: p.popen.pid for name, p in rig.services.items()}
    rig.set_goal(2)
    t_goal = time.time_ns()

    def moving_since() -> int | None:
        for t, p in rig.observer.get(keys.ROBOT_STATE):
            if t > t_goal and np.abs(JointState.decode(p).qdot).max() > 0.02:
                return t
        return None

    deadline = time.monotonic() + 20
    while moving_since() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert moving_since() is not None, "the arm never moved toward the second goal"
    time.sleep(0.3)
    t_cut = time.time_ns()
    rig.hosts.set_link("perception", "link", up=False)
    try:
        time.sleep(2.0)
    finally:
        t_back = time.time_ns()
        rig.hosts.set_link("perception", "link", up=True)

    cmds = [(c.stamps["servo"], c) for c in (JointCommand.decode(p) for _, p in rig.observer.get(keys.SERVO_COMMAND))]
    holds = [(t, st) for t, st in rig.statuses(t_cut) if t < t_back and st.phase == "hold"]
    assert holds, "the servo never reported a hold while the perception host was cut off"
    t_first_hold = holds[0][0]
    # the last command a camera frame drove (a stale hold carries the servo's stamp only)
    t_last, last = [(t, c) for t, c in cmds if t < t_back and "capture" in c.stamps][-1]
    assert np.abs(last.qdot).max() > STILL, "the servo's last command before the cut was already zero"
    states = [(JointState.decode(p).stamps["robot"], JointState.decode(p)) for _, p in
              rig.observer.get(keys.ROBOT_STATE)]
    after = [(t, float(np.abs(s.qdot).max())) for t, s in states if t_last < t < t_back]
    # the last command reaches robot_sim a few ms after it was sent (and the arm may have been still between
    # two commands when perception is slow): the stop is the first still state after the last moving one
    moving = [t for t, v in after if v >= STILL]
    assert moving, "the last command before the cut did not move the arm"
    still = [t for t, v in after if t > moving[-1]]
    assert still, f"the arm never stopped: speeds {after[-5:]}"
    stop_s = (still[0] - t_last) / 1e9
    stale = [st for _, st in holds if "older than" in st.reason]
    hold_s = (t_first_hold - t_last) / 1e9
    print(f"\n[cut] last command {(t_last - t_cut) / 1e9:+.3f} s from the cut; arm still {stop_s:.3f} s after it "
          f"(watchdog {WATCHDOG_S} s), and until the link came back {(t_back - still[0]) / 1e9:.2f} s later; first "
          f"hold on servo/status {hold_s:.3f} s after it: {holds[0][1].reason!r}")
    assert stop_s <= WATCHDOG_S + STATE_SLACK_S, f"the arm stopped {stop_s:.3f} s after the last command"
    first_zero = min(t for t, c in cmds if t > t_last)        # the servo's first hold command
    assert still[0] < first_zero, "the servo's hold stopped the arm, not robot_sim's watchdog"
    assert stale, f"no stale-input hold on servo/status: {[st.reason for _, st in holds]}"
    assert hold_s <= STALE_S + 0.3, f"the servo reported the stale input {hold_s:.2f} s after its last command"

    settled = rig.wait_converged(t_back, CONVERGE_TIMEOUT_S)
    resumed = [t for t, st in rig.statuses(t_back) if st.phase in ("servo", "converged")]
    print(f"  link back: servo out of hold {(resumed[0] - t_back) / 1e9 if resumed else float('nan'):.2f} s "
          f"later; converged {settled} s after the link came back")
    assert settled is not None, "the loop did not converge after the link came back"
    assert {name: p.popen.pid for name, p in rig.services.items() if p.running} == pids, "a process was restarted"


def test_the_inpainter_cut_off_alone_detect_falls_back_to_raw_frames_and_resumes(rig) -> None:
    deadline = time.monotonic() + 10
    while not all("inpaint" in k.stamps for k in _detections(rig)[-3:]) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert all("inpaint" in k.stamps for k in _detections(rig)[-3:]), "detect is not on inpainted frames"
    t_cut = time.time_ns()
    rig.stop_proxy("inpaint")            # the inpainter's only link to the router
    try:
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not any("inpaint" not in k.stamps for k in _detections(rig, t_cut)):
            time.sleep(0.05)
        time.sleep(1.0)
    finally:
        t_back = time.time_ns()
        rig.start_proxy("inpaint", netns.INPAINT_PORT)
    after = [k for k in _detections(rig, t_cut) if k.stamps["detect"] < t_back]
    raw = [k for k in after if "inpaint" not in k.stamps]
    assert raw, "detect never fell back to camera/image"
    # inpainted frames already past the inpainter's link when it was cut still arrive (the router's and the
    # proxy's buffers, 20 ms each way): detect's rule counts 0.5 s from the last inpainted frame it got
    inpainted = [k for k in after if "inpaint" in k.stamps and k.stamps["detect"] < raw[0].stamps["detect"]]
    last = inpainted[-1] if inpainted else None
    gap_s = (raw[0].stamps["detect"] - (last.stamps["detect"] if last else t_cut)) / 1e9
    from_cut_s = (raw[0].stamps["detect"] - t_cut) / 1e9
    flight = f"{(last.stamps['detect'] - last.stamps['inpaint']) / 1e9:.3f} s" if last else "-"
    print(f"\n[inpainter cut] first raw detection {gap_s:.3f} s after the last inpainted one, {from_cut_s:.3f} s "
          f"after the cut ({len(inpainted)} inpainted frames still in flight at the cut; the last one's "
          f"inpaint -> detect {flight})")
    assert gap_s <= FALLBACK_S + 0.15, f"first raw detection {gap_s:.3f} s after the last inpainted one"
    assert from_cut_s <= FALLBACK_S + 1.0, f"first raw detection {from_cut_s:.3f} s after the cut"
    assert all("inpaint" not in k.stamps for k in after if k.stamps["detect"] > raw[0].stamps["detect"]), \
        "inpainted frames while the inpainter was cut off"

    deadline = time.monotonic() + 20
    back: list[Keypoints] = []
    while time.monotonic() < deadline and len(back) < 5:
        time.sleep(0.2)
        back = [k for k in _detections(rig, t_back) if "inpaint" in k.stamps]
    assert len(back) >= 5, "detect did not go back to the inpainter's frames"
    print(f"  link back: inpainted detections again {(back[0].stamps['detect'] - t_back) / 1e9:.2f} s later "
          "(the inpainter's Zenoh client reconnects by itself)")
    seqs = [k.seq for k in _detections(rig)]
    assert all(b > a for a, b in zip(seqs, seqs[1:])), "detect/keypoints ran backwards in seq"
    rig.check_running()


@pytest.fixture(scope="module")
def mesh(tmp_path_factory):
    for hosts in _open:
        hosts.close()
    with netns.Hosts(log_dir=tmp_path_factory.mktemp("mesh")) as hosts:
        r = netns.Rig(hosts, _settings(), mesh=True, zenoh=ZENOH_SLOW_LINK)
        try:
            yield r.start()
        finally:
            r.close()


def test_the_loop_converges_through_two_linked_routers(mesh) -> None:
    names = {p.name: p.host for p in mesh.routers}
    assert names == {"router": "camera", "router-perception-site": "link"}, names
    goal = mesh.set_goal(1)
    t_goal = time.time_ns()
    settled = mesh.wait_converged(t_goal, CONVERGE_TIMEOUT_S + 10)
    dets = _detections(mesh, t_goal)
    lat = [(k.stamps["detect"] - k.stamps["capture"]) / 1e6 for k in dets if "capture" in k.stamps]
    print(f"\n[mesh] converged {settled} s after the goal; capture->detect p50 {_p(lat, 50):.0f} ms; "
          f"truth {_truth_error(mesh, goal):.2f} px from the goal")
    assert settled is not None, "the loop did not converge through the two routers"
    assert _truth_error(mesh, goal) <= 10.0
    assert statistics.mean("inpaint" in k.stamps for k in dets) >= 0.75, "detect was not reading inpainted frames"


def test_a_20mbit_link_between_camera_and_perception_drops_frames_and_the_loop_converges(mesh) -> None:
    hosts, obs = mesh.hosts, mesh.observer
    limited = (("camera", "link"), ("link", "camera"))   # the link between the sites, both directions

    def counters() -> tuple[int, int]:
        """(camera frames so far: camera/truth, one a frame, seen in the robot host; frames that reached the
        inpainter: its inbox counts every arrival), read at about the same time."""
        return obs.count(keys.CAMERA_TRUTH), obs.stats("inpaint")["received"]

    def delivered(a, b) -> float:
        return (b[1] - a[1]) / max(1, b[0] - a[0])

    t_free, free0 = time.time_ns(), counters()
    time.sleep(3.0)
    free1 = counters()
    free_lat = _latency_ms([k for k in _detections(mesh, t_free)])
    try:
        for host, toward in limited:
            hosts.limit(host, toward, rate="20mbit")
    except netns.NetnsError as exc:
        hosts.unlimit("camera", "link")
        pytest.skip(f"no tbf qdisc here: {exc}")
    try:
        t_lim, qd0 = time.time_ns(), hosts.qdisc_stats("camera", "link")
        lim0, t_lim0 = counters(), time.time_ns()
        mesh.set_goal(3)
        t_goal = time.time_ns()
        print(f"\n  goal answered {(t_goal - t_lim) / 1e9:.1f} s after the limit")
        settled = mesh.wait_converged(t_goal, CONVERGE_TIMEOUT_S + 15)
        t_lim1, lim1 = time.time_ns(), counters()
        qd, t_end = hosts.qdisc_stats("camera", "link"), time.time_ns()
    finally:
        for host, toward in limited:
            hosts.unlimit(host, toward)

    span_s = (t_end - t_lim) / 1e9
    dets = [k for k in _detections(mesh, t_lim) if k.stamps.get("capture", 0) > t_lim]  # captured under the limit
    lat = _latency_ms(dets)
    late = lat[len(lat) // 2:]
    rate_mbit = (qd["sent"] - qd0["sent"]) * 8 / 1e6 / span_s
    print(f"\n[tbf 20 Mbit/s] camera frames reaching the inpainter: {100 * delivered(free0, free1):.0f} % unlimited, "
          f"{100 * delivered(lim0, lim1):.0f} % limited; the camera site's egress sent {rate_mbit:.1f} Mbit/s "
          f"(tbf dropped {qd['dropped'] - qd0['dropped']} packets); {len(dets) / span_s:.1f} detections/s, "
          f"{100 * np.mean(['inpaint' in k.stamps for k in dets]):.0f} % inpainted; capture->detect p50 "
          f"{_p(lat, 50):.0f} p95 {_p(lat, 95):.0f} ms (second half p95 {_p(late, 95):.0f}; unlimited p50 "
          f"{_p(free_lat, 50):.0f} p95 {_p(free_lat, 95):.0f}); converged {settled} s after the goal")
    count_s = (t_lim1 - t_lim0) / 1e9
    published, arrived = (lim1[0] - lim0[0]) / count_s, (lim1[1] - lim0[1]) / count_s
    print(f"  camera {published:.1f} frames/s, {arrived:.1f}/s reached the inpainter: "
          f"{100 * (1 - arrived / published):.0f} % dropped (the link carries {LINK_FPS:.1f} frames/s)")
    assert rate_mbit <= 21.0, f"{rate_mbit:.1f} Mbit/s through a 20 Mbit/s limit"
    assert published > 1.5 * LINK_FPS, f"the camera published {published:.1f} frames/s: no congestion to test"
    assert arrived <= 1.1 * LINK_FPS, f"{arrived:.1f} frames/s arrived through a {LINK_FPS:.1f} frames/s link"
    # queued instead of dropped, the backlog would grow with the run (the camera offers ~2.8 times the link)
    assert _p(lat, 95) <= 2000 and _p(late, 95) <= 2000, "frames queued behind the limit instead of being dropped"
    assert settled is not None, "the loop did not converge through the 20 Mbit/s link"
