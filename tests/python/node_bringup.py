"""Bring-up test: an independent DDS (Eclipse Cyclone DDS, PyPI `cyclonedds`, no ROS) drives a
dept3r_node started with `lifecycle:=true use_sim_time:=true` through its services, as
`ros2 lifecycle` and `ros2 service call` would.

Checks: get_state answers (unconfigured, inactive, active); configure, activate, deactivate,
cleanup and a refused transition; outputs appear only while active; `~/reset` answers; the
`~/transition_event` topic; a `/rosout` record from the node (name, level, file, line);
diagnostics stamped with the `/clock` time; one transport only (frames also offered on
`<image>/compressed` are not read) and a repeated stamp dropped and counted.

Services use ros2-client's Enhanced mapping: requests on rq/<service>Request, replies on
rr/<service>Reply, no header in the payload. Run by tests/node_bringup.rs inside a private
network namespace; prints one JSON line.

usage: node_bringup.py DOMAIN SECONDS
"""

import json
import os
import sys
import time

DOMAIN = int(sys.argv[1])
SECONDS = float(sys.argv[2])
DEADLINE = time.time() + SECONDS

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from ros_idl import LOCALHOST_URI  # noqa: E402

os.environ["CYCLONEDDS_URI"] = LOCALHOST_URI

from cyclonedds.core import Policy, Qos  # noqa: E402
from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.pub import DataWriter  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402
from cyclonedds.util import duration  # noqa: E402
from ros_idl import (  # noqa: E402
    Time, Header, Image, CameraInfo, CompressedImage, PointCloud2, DiagnosticArray, camera_info,
    EmptyRequest, TriggerResponse, LifecycleTransition, TransitionEvent, ChangeStateRequest,
    ChangeStateResponse, GetStateRequest, GetStateResponse, GetAvailableTransitionsRequest,
    GetAvailableTransitionsResponse, Log, Clock,
)

W, H, F = 280, 224, 200.0
reliable = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.History.KeepLast(10),
               Policy.Durability.Volatile)
best_effort = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(10),
                  Policy.Durability.Volatile)
latched = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)),
              Policy.History.KeepLast(1000), Policy.Durability.TransientLocal)

dp = DomainParticipant(DOMAIN)
img_w = DataWriter(dp, Topic(dp, "rt/image", Image), qos=reliable)
comp_w = DataWriter(dp, Topic(dp, "rt/image/compressed", CompressedImage), qos=reliable)
info_w = DataWriter(dp, Topic(dp, "rt/camera_info", CameraInfo), qos=reliable)
clock_w = DataWriter(dp, Topic(dp, "rt/clock", Clock), qos=best_effort)
points_r = DataReader(dp, Topic(dp, "rt/dept3r/points", PointCloud2), qos=best_effort)
diag_r = DataReader(dp, Topic(dp, "rt/diagnostics", DiagnosticArray), qos=reliable)
events_r = DataReader(dp, Topic(dp, "rt/dept3r/transition_event", TransitionEvent), qos=reliable)
rosout_r = DataReader(dp, Topic(dp, "rt/rosout", Log), qos=latched)


class Service:
    def __init__(self, name, req_type, resp_type):
        self.name = name
        self.w = DataWriter(dp, Topic(dp, f"rq/dept3r/{name}Request", req_type), qos=reliable)
        self.r = DataReader(dp, Topic(dp, f"rr/dept3r/{name}Reply", resp_type), qos=reliable)

    def wait_matched(self, timeout=20.0):
        """Waits until the node's request reader and reply writer are matched, so that a
        request is neither lost nor sent twice."""
        end = min(time.time() + timeout, DEADLINE)
        while time.time() < end:
            if self.w.get_matched_subscriptions() and self.r.get_matched_publications():
                return
            time.sleep(0.05)
        raise RuntimeError(f"service {self.name} not discovered")

    def call(self, req, timeout=30.0):
        """Sends `req` once and waits for the reply."""
        self.wait_matched()
        self.r.take(N=100)
        self.w.write(req)
        end = min(time.time() + timeout, DEADLINE)
        while time.time() < end:
            got = self.r.take(N=1)
            if got:
                return got[0]
            time.sleep(0.02)
        raise RuntimeError(f"no reply from {self.name}")


change_state = Service("change_state", ChangeStateRequest, ChangeStateResponse)
get_state = Service("get_state", GetStateRequest, GetStateResponse)
transitions = Service("get_available_transitions", GetAvailableTransitionsRequest,
                      GetAvailableTransitionsResponse)
reset = Service("reset", EmptyRequest, TriggerResponse)

report = {"errors": [], "steps": {}}
err = report["errors"]
pixels = bytes((x * 255 // W) if c == 0 else (y * 255 // H) if c == 1 else 90
               for y in range(H) for x in range(W) for c in range(3))
state = {"sec": 7000, "raw_sent": 0, "points": [], "diag": [], "events": [], "logs": []}


def collect():
    # /rosout records expire after their 10 s lifespan, in the reader too: take them as they come.
    state["logs"].extend(rosout_r.take(N=200))
    state["points"].extend(points_r.take(N=50))
    state["diag"].extend(diag_r.take(N=50))
    state["events"].extend(events_r.take(N=50))


def pump(seconds, until=None, duplicate=False):
    """Publishes /clock, CameraInfo and an image each 100 ms (also offered on
    image/compressed, which the node must not read), for `seconds` or until `until()`."""
    end = min(time.time() + seconds, DEADLINE)
    while time.time() < end:
        sec = state["sec"]
        clock_w.write(Clock(Time(sec, 0)))
        hdr = Header(Time(sec, 0), "bringup_optical")
        info_w.write(camera_info(sec, 0, "bringup_optical", W, H, F))
        img_w.write(Image(hdr, H, W, "rgb8", 0, W * 3, pixels))
        state["raw_sent"] += 1
        if duplicate:
            img_w.write(Image(hdr, H, W, "rgb8", 0, W * 3, pixels))
            state["raw_sent"] += 1
        comp_w.write(CompressedImage(hdr, "png", b"not a png"))
        state["sec"] += 1
        time.sleep(0.1)
        collect()
        if until and until():
            return True
    return False


def transition(tid, label=""):
    return change_state.call(ChangeStateRequest(LifecycleTransition(tid, label))).success


def current():
    s = get_state.call(GetStateRequest(0)).current_state
    return (s.id, s.label)


try:
    steps = report["steps"]
    steps["initial"] = current()
    if steps["initial"] != (1, "unconfigured"):
        err.append(f"initial state {steps['initial']}")
    steps["activate_unconfigured"] = transition(3)
    if steps["activate_unconfigured"]:
        err.append("activate accepted while unconfigured")
    steps["configure"] = transition(1)
    steps["after_configure"] = current()
    if not steps["configure"] or steps["after_configure"] != (2, "inactive"):
        err.append(f"configure: {steps['configure']} {steps['after_configure']}")
    labels = sorted(t.transition.label for t in
                    transitions.call(GetAvailableTransitionsRequest(0)).available_transitions)
    steps["inactive_transitions"] = labels
    if labels != ["activate", "cleanup", "shutdown"]:
        err.append(f"transitions from inactive: {labels}")
    pump(1.5)
    steps["points_while_inactive"] = len(state["points"])
    if state["points"]:
        err.append("points published while inactive")
    steps["activate"] = transition(3)
    steps["after_activate"] = current()
    if not steps["activate"] or steps["after_activate"] != (3, "active"):
        err.append(f"activate: {steps['activate']} {steps['after_activate']}")
    pump(30, until=lambda: len(state["points"]) >= 2)
    steps["points_while_active"] = len(state["points"])
    if len(state["points"]) < 2:
        err.append(f"{len(state['points'])} clouds while active")
    # Every image twice: the repeat's stamp is already in the window.
    pump(1.5, duplicate=True)
    r = reset.call(EmptyRequest(0))
    steps["reset"] = {"success": r.success, "message": r.message}
    if not r.success or "window emptied" not in r.message:
        err.append(f"reset answered {r}")
    pump(30, until=lambda: len(state["points"]) >= steps["points_while_active"] + 2)
    steps["deactivate"] = transition(4)
    # A window in flight may still finish; after that nothing is published.
    pump(1.0)
    before = len(state["points"])
    pump(2.0)
    steps["points_after_deactivate"] = len(state["points"]) - before
    if not steps["deactivate"] or len(state["points"]) != before:
        err.append(f"deactivate: {steps['deactivate']}, {len(state['points']) - before} clouds after")
    steps["cleanup"] = transition(0, "cleanup")
    steps["after_cleanup"] = current()
    if not steps["cleanup"] or steps["after_cleanup"] != (1, "unconfigured"):
        err.append(f"cleanup: {steps['cleanup']} {steps['after_cleanup']}")
    pump(1.5)
except RuntimeError as e:
    err.append(str(e))

collect()
events = [(e.transition.id, e.start_state.label, e.goal_state.label) for e in state["events"]]
report["events"] = events
for want in [(1, "unconfigured", "configuring"), (10, "configuring", "inactive"),
             (3, "inactive", "activating"), (30, "activating", "active"),
             (4, "active", "deactivating"), (40, "deactivating", "inactive"),
             (2, "inactive", "cleaningup"), (20, "cleaningup", "unconfigured")]:
    if want not in events:
        err.append(f"transition event {want} missing")

logs = state["logs"]
mine = [g for g in logs if g.name == "dept3r"]
report["rosout"] = len(mine)
located = [g for g in mine if g.level == 20 and g.file.endswith(".rs") and g.line > 0 and g.msg]
if not located:
    err.append(f"no info record with file and line from the node on /rosout ({len(logs)} records)")
else:
    report["rosout_example"] = {"msg": located[0].msg, "file": located[0].file,
                                "line": located[0].line, "function": located[0].function,
                                "stamp": located[0].stamp.sec}

# Diagnostics: stamped on /clock, one transport, the repeats counted.
# Before the first /clock the node's time is 0, as rclcpp's.
stamps = [d.header.stamp.sec for d in state["diag"] if d.header.stamp.sec]
report["diagnostics_stamps"] = stamps[:3] + stamps[-3:]
if len(stamps) < 3 or not all(7000 <= s <= state["sec"] for s in stamps):
    err.append(f"diagnostics not stamped with /clock: {stamps}")
values = {}
for d in state["diag"]:
    for st in d.status:
        values = {kv.key: kv.value for kv in st.values}
report["diagnostics"] = {k: v for k, v in values.items()
                         if k.startswith("bad input") or k in
                         ("images received", "reset requests", "lifecycle state")}
received = int(values.get("images received", "0"))
report["raw_sent"] = state["raw_sent"]
if not 0 < received <= state["raw_sent"]:
    err.append(f"{received} images received for {state['raw_sent']} raw ones sent")
if int(values.get("bad input: stamp already in the window", "0")) < 1:
    err.append("repeated stamps were not counted")
if any("undecodable" in k or "compressed" in k for k in values):
    err.append("the compressed stream was read")
if values.get("reset requests") != "1":
    err.append(f"reset requests {values.get('reset requests')}")
print(json.dumps(report))
sys.stdout.flush()
