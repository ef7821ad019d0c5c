"""The step path's wait loop (snn_mh_contract.node_support.LeanLoop) over real DDS: raw tables
published and taken as the step-path nodes do, every message once and in order."""

import numpy as np
from std_msgs.msg import Float64MultiArray, Int64MultiArray

from snn_mh_contract import contract as c


def test_raw_tables_through_the_lean_loop_all_arrive_in_order(domain_id):
    """The step path as the nodes run it (raw=True subscription, bytes published, the node
    spun by node_support.LeanLoop): lockstep rounds and a burst of unanswered states, every
    message arrives once and in order, the node's timer keeps firing, and the loop lets go of
    the node cleanly."""
    import threading

    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from snn_mh_contract.node_support import LeanLoop
    from snn_mh_launch import graph

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    policy = rclpy.create_node("lean_policy", context=ctx)
    seen, ticks = [], []
    answers = policy.create_publisher(Int64MultiArray, c.TOPIC_ACTION, c.STEP_QOS)

    def on_state(data):
        ids, obs = c.decode_state_table(data, 4)
        seen.append(int(ids[0, 2]))
        answers.publish(c.encode_action_table(np.column_stack([ids, [1] * len(ids)])))

    policy.create_subscription(Float64MultiArray, c.TOPIC_STATE, on_state, c.STEP_QOS, raw=True)
    policy.create_timer(0.02, lambda: ticks.append(1))
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(policy)
    loop = LeanLoop(policy, executor)
    stop = threading.Event()
    errors = []

    def spin():
        try:
            while not stop.is_set():
                loop.spin_once(0.05)
        except Exception as exc:  # reported below
            errors.append(exc)

    thread = threading.Thread(target=spin)
    thread.start()
    plant = graph.InProcessNode(domain_id, "plant")
    try:
        got = []
        states = plant.node.create_publisher(Float64MultiArray, c.TOPIC_STATE, c.STEP_QOS)
        plant.node.create_subscription(
            Int64MultiArray, c.TOPIC_ACTION, got.append, c.STEP_QOS, raw=True
        )
        plant.spin_until(
            lambda: states.get_subscription_count() and answers.get_subscription_count(), 20
        )
        obs = np.array([[0.1, 0.2, 0.3, 0.4]])
        for step in range(300):  # lockstep, as gym_bridge and snn_policy
            states.publish(c.encode_state_table(np.array([[1, 0, step]]), obs))
            plant.spin_until(lambda: len(got) > step, 10)
        for step in range(1000, 1400):  # a burst: 400 states before any answer is read
            states.publish(c.encode_state_table(np.array([[1, 0, step]]), obs))
        plant.spin_until(lambda: len(got) == 700, 20)
        want = list(range(300)) + list(range(1000, 1400))
        assert seen == want
        assert [int(c.decode_action_table(m)[0, 2]) for m in got] == want
        assert len(ticks) >= 2 and not errors
    finally:
        stop.set()
        thread.join(5)
        plant.close()
        loop.close()
        policy.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert not thread.is_alive() and not errors
