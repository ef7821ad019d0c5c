"""Drive a robot with a trained controller: the robot-mode rig emulator (or a real robot's
topics), snn_controller_node and a bag recorder, for a while; writes <run>/deploy.json.

    ros2 run snn_mh_launch deploy --run runs/<run> [--duration 60] [--robot rig|none]
        [--rig-param ...] [--controller-param ...] [--domain-id N]

This is what `make deploy` calls (docs/deploy.md); `ros2 launch snn_mh_launch
controller.launch.py` starts the same nodes (both take them from tables.deploy_plan).  Nodes,
as separate processes on loopback and one ROS_DOMAIN_ID, started and watched as `evaluate`
does (graph.Supervisor; one that fails to start, or exits, ends the run with its own error
line):

    recorder     snn_mh_bag recorder_node: the state and command topics and /diagnostics,
                 into <run>/deploy_bag (deploy_bag.1, ... if it exists)
    rig          rig_emulator cartpole_rig_node mode:=robot at real time (--robot rig):
                 /joint_states out, /effort_controller/commands in; none with --robot none
                 (a real robot's driver and ros2_control publish and take those topics)
    controller   snn_policy snn_controller_node params_file:=<the network>, with the
                 cart-pole's limits (the rig's track and angle limits) unless given

The clock starts when the controller is up; after --duration seconds of wall time (0: until
Ctrl-C; Ctrl-C ends any run early) the rig and the controller are stopped together, then the
recorder, which has their final /diagnostics by then.  The figures -- uptime, falls and the
balance between them (the rig), commands, watchdog and e-stop events and the state->command
latency percentiles (the controller) -- are read back from the bag, printed, and written
into <run>/deploy.json.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import time
from pathlib import Path

from snn_mh_contract.node_support import EXIT_CONFIG_ERROR
from snn_mh_core.evaluation import known_holds
from snn_mh_core.hold import balance_figure, describe
from snn_mh_launch import cli, graph, tables
from snn_policy.controller_core import NetworkError, load_network

TOOL = "deploy"
DEPLOY_JSON = "deploy.json"


def say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def parse_args(argv=None):
    return cli.parser(TOOL, tables.DEPLOY_ARGUMENTS, __doc__).parse_args(argv)


# -- the figures, from the bag -----------------------------------------------------------------
def read_bag(bag: Path, topics: list[str]) -> dict:
    """Per topic its message count, and the last /diagnostics status of every node."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    counts = {t: 0 for t in topics}
    status: dict[str, dict] = {}
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _stamp, raw in reader.messages():
            if conn.topic in counts:
                counts[conn.topic] += 1
            if conn.topic == "/diagnostics":
                for s in reader.deserialize(raw, conn.msgtype).status:
                    status[s.name] = {kv.key: kv.value for kv in s.values}
    return {"messages": counts, "status": status}


def realtime_report(nodes: dict, params: dict) -> dict:
    """Per node the SCHED_FIFO priority it asked for and whether the OS granted it (its log
    says: node_support.set_realtime_priority)."""
    out = {}
    for name, node in nodes.items():
        priority = int(params[name].get("realtime_priority", tables.REALTIME_PRIORITY))
        log = node.log.read_text() if node.log.exists() else ""
        out[name] = {
            "priority": priority,
            "applied": priority > 0 and f"SCHED_FIFO priority {priority} on" in log,
        }
    return out


def number(values: dict, key: str, kind=float):
    value = values.get(key)
    return None if value is None else kind(float(value))


def rig_figures(status: dict | None) -> dict | None:
    if status is None:
        return None
    balances = json.loads(status.get("balances_s", "[]"))
    current = number(status, "balance_s") or 0.0
    return {
        "uptime_s": number(status, "uptime_s"),
        "plant_time_s": number(status, "plant_time_s"),
        "falls": number(status, "falls", int),
        "track_estops": number(status, "track_estops", int),
        "balances_s": balances,  # every balance ended by a fall, in order
        "balance_at_stop_s": current,
        "longest_balance_s": number(status, "longest_balance_s"),
        "mean_balance_s": (sum(balances) + current) / (len(balances) + 1),  # the last included
        "state_at_stop": status.get("state"),
        "commands_received": number(status, "commands_received", int),
        "commands_ignored": number(status, "commands_ignored", int),
        "commands_saturated": number(status, "commands_saturated", int),
        "periods_without_command": number(status, "periods_without_command", int),
        "joint_states": number(status, "joint_states", int),
        "tick_overruns": number(status, "tick_overruns", int) or 0,
        "dropped": {k[8:]: int(v) for k, v in status.items() if k.startswith("dropped.")},
    }


def controller_figures(status: dict | None) -> dict | None:
    if status is None:
        return None

    def latency(name):
        return {q: number(status, f"{name}_{q}_us") for q in ("p50", "p99", "max")}

    return {
        "commands": number(status, "commands", int) or 0,
        "safe_commands": number(status, "safe_commands", int) or 0,
        "watchdog_events": number(status, "watchdog_events", int) or 0,
        "estop_events": number(status, "estop_events", int) or 0,
        "states_outside_limits": number(status, "states_outside_limits", int) or 0,
        "latency_us": latency("latency"),  # state's source timestamp -> command published
        "compute_us": latency("compute"),  # state's arrival -> command published
        "dropped": {k[8:]: int(v) for k, v in status.items() if k.startswith("dropped.")},
    }


def summary_lines(report: dict) -> list[str]:
    lines = []
    rig, ctl = report["rig"], report["controller"]
    if rig is not None:
        balances = rig["balances_s"] + [rig["balance_at_stop_s"]]
        lines.append(
            f"up {rig['uptime_s']:.1f} s balancing of {rig['plant_time_s']:.1f} s plant time; "
            f"falls {rig['falls']}; uptime between falls "
            + ", ".join(f"{b:.1f}" for b in balances[:12])
            + (" ..." if len(balances) > 12 else "")
            + f" s (longest {rig['longest_balance_s']:.1f} s)"
        )
    if ctl is not None:
        lat, comp = ctl["latency_us"], ctl["compute_us"]

        def ms(v):
            return "n/a" if v is None else f"{v / 1000:.2f} ms"

        lines.append(
            f"{ctl['commands']} commands; watchdog events {ctl['watchdog_events']}, "
            f"e-stops {ctl['estop_events']}; state->command latency p50 {ms(lat['p50'])}, "
            f"p99 {ms(lat['p99'])} (max {ms(lat['max'])}; in the controller p99 "
            f"{ms(comp['p99'])})"
        )
        if not ctl["commands"]:
            topic = report.get("topics", {}).get("state", tables.STATE_TOPIC)
            lines.append(
                f"the controller got no usable state on {topic}: is the robot publishing it, "
                f"on ROS_DOMAIN_ID={report.get('domain_id')}? (its log: {report.get('logs')})"
            )
    else:
        lines.append("no /diagnostics from the controller in the bag")
    return lines


def deploy(argv=None) -> int:
    args = parse_args(argv)
    target = Path(args.run).resolve()
    try:
        network = load_network(str(target))  # the controller checks it again
    except NetworkError as exc:
        say(f"[deploy] {exc}")
        return EXIT_CONFIG_ERROR
    run = Path(network.path).parent
    if not known_holds(run):  # how long it balances beyond an episode is not known
        say(
            f"[deploy] warning: {run} has no hold figure (falls and MTBF over long episodes): "
            f"measure one first, make evaluate RUN={run} HOLD_S=600 "
            f'PLANT_PARAMS="randomize:=rig" (docs/deploy.md)'
        )
    if args.duration < 0 or not math.isfinite(args.duration):
        say(f"[deploy] --duration must be >= 0 seconds, got {args.duration}")
        return 2
    if not os.access(run, os.W_OK):
        say(f"[deploy] cannot write deploy.json into {run}: not writable")
        return 2
    logs = run / "logs" / f"deploy-{args.robot}"
    try:
        logs.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        say(f"[deploy] cannot create {logs}: {exc.strerror or exc}")
        return 2
    domain = tables.pick_domain_id(args.domain_id)
    env = graph.workspace_env(domain)
    env["ROS_LOG_DIR"] = str(logs / "ros")
    bag = tables.next_bag(run, "deploy_bag")
    plan = tables.deploy_plan(network.path, args.robot, bag, args.rig_param, args.controller_param)
    state_topic, command_topic = plan.state_topic, plan.command_topic
    rig_params, controller_params = plan.rig_params, plan.controller_params
    low, high = plan.limits

    def node(start: tables.NodeStart) -> graph.SupervisedNode:
        log = logs / f"{start.name}.log"
        log.write_text("")  # this deployment's log (the launcher waits for its lines)
        return graph.SupervisedNode.of(start, env, log)

    recorder, controller = node(plan.recorder), node(plan.controller)
    rig = node(plan.rig) if plan.rig else None
    nodes = graph.Supervisor(env, restart=False, say=say)
    stop_requested: list[int] = []
    signal.signal(signal.SIGINT, lambda signum, _f: stop_requested.append(signum))
    signal.signal(signal.SIGTERM, lambda signum, _f: stop_requested.append(signum))
    how_long = "until Ctrl-C" if args.duration == 0 else f"for {args.duration:g} s"
    robot = "the robot-mode rig emulator" if args.robot == "rig" else f"the robot on {state_topic}"
    print(
        f"[deploy] {network.describe()} driving {robot} {how_long}; ROS_DOMAIN_ID={domain} "
        f"ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST",
        flush=True,
    )
    started, load_at_start = None, os.getloadavg()[0]
    try:
        # recorder, controller, then the rig: every state and every command is in the bag
        nodes.start(recorder)
        nodes.wait_for_line(recorder, "ready")
        nodes.start(controller)
        nodes.wait_for_line(controller, "controlling with")
        if rig is not None:
            nodes.wait_for_line(recorder, f"matched {command_topic}")
            nodes.wait_for_line(recorder, f"recording {state_topic}")
            nodes.start(rig)  # it publishes once the controller and the recorder subscribe
            nodes.wait_for_line(rig, "publishing readings")
        started = time.monotonic()
        while not stop_requested and (
            args.duration == 0 or time.monotonic() - started < args.duration
        ):
            nodes.check()
            time.sleep(0.05)
    except graph.NodeFailed as exc:
        nodes.stop()
        say(f"[deploy] {exc}")
        rc = exc.node.proc.returncode
        return rc if rc and rc > 0 else 1
    except (RuntimeError, FileNotFoundError) as exc:  # a node that did not come up
        nodes.stop()
        say(f"[deploy] {exc}")
        return 1
    finally:
        wall_s = time.monotonic() - started if started is not None else 0.0
        # the robot and its controller stop together (neither outlives the other by more than
        # a control period), then the recorder, after their final /diagnostics
        nodes.stop([n for n in (rig, controller) if n is not None and n.proc is not None])
        time.sleep(0.5)
        nodes.stop([recorder] if recorder.proc is not None else [])
    if recorder.proc.returncode not in (0, 130):
        say(f"[deploy] the recorder failed ({recorder.proc.returncode}); log {recorder.log}")
        return 1
    try:
        bagged = read_bag(bag, [state_topic, command_topic])
    except Exception as exc:  # rosbags raises its own errors on a bag it cannot read
        say(f"[deploy] cannot read the bag {bag}: {exc}")
        return 1
    report = {
        "network": {"file": network.path, "kind": network.kind, "about": network.about},
        "robot": args.robot,
        "duration_s": args.duration,
        "wall_s": round(wall_s, 3),
        "stopped_by": "signal" if stop_requested else "duration",
        "rig": rig_figures(bagged["status"].get("/cartpole_rig")) if args.robot == "rig" else None,
        "controller": controller_figures(bagged["status"].get("/snn_controller")),
        "rig_params": rig_params if args.robot == "rig" else None,
        "controller_params": {  # ±inf (no limit) as null: JSON has no infinity
            "obs_low": [v if math.isfinite(v) else None for v in low],
            "obs_high": [v if math.isfinite(v) else None for v in high],
            **controller_params,
        },
        "topics": {"state": state_topic, "command": command_topic},
        "bag": str(bag),
        "bag_messages": bagged["messages"],
        "logs": str(logs),
        "domain_id": domain,
        "host": {  # latency figures mean something on a quiet machine only
            "cpus": os.cpu_count(),
            "realtime": realtime_report(
                {"rig": rig, "controller": controller}
                if args.robot == "rig"
                else {"controller": controller},
                {"rig": rig_params, "controller": controller_params},
            ),
            "load_average_start": load_at_start,
            "load_average_end": os.getloadavg()[0],
        },
    }
    rig_fig = report["rig"]
    report["hold"] = (
        balance_figure(rig_fig["balances_s"], rig_fig["balance_at_stop_s"], rig_fig["uptime_s"])
        if rig_fig is not None and rig_fig["uptime_s"] is not None
        else None
    )
    path = run / DEPLOY_JSON
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)
    for line in summary_lines(report):
        print(f"[deploy] {line}", flush=True)
    busy = max(load_at_start, report["host"]["load_average_end"])
    if busy > (os.cpu_count() or 1):
        say(
            f"[deploy] note: load average {busy:.1f} on {os.cpu_count()} CPUs: a busy machine; "
            f"timing figures (latency, watchdog events) are as much the machine's as the "
            f"controller's"
        )
    hold = describe(report["hold"]) if report["hold"] else "no rig figures, no MTBF"
    print(f"[deploy] {hold}; wrote {path}; bag {bag}", flush=True)
    return 0


def main(argv=None) -> int:
    return cli.finish(TOOL, deploy(argv))


if __name__ == "__main__":
    sys.exit(main())
