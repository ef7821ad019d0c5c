"""The codec: round trips, and every malformed input raises ContractError with a reason."""

import json

import numpy as np
import pytest
from std_msgs.msg import Float64MultiArray, Int64MultiArray, MultiArrayDimension, String

from snn_mh_contract import contract as c
from snn_mh_core.lif import LifShape


def request(**kw):
    base = dict(
        episode_id=3, attempt=1, proposal_id=2, role="proposal", seed=7, theta=[0.5, -1.0, 2.0]
    )
    base.update(kw)
    return c.EpisodeRequest(**base)


def test_request_and_result_round_trip():
    req = request(theta=[0.1, 1e-300, -3.25])
    back = c.decode_request(c.encode_request(req), n_params=3)
    assert back == req
    res = c.EpisodeResult(
        episode_id=3,
        attempt=1,
        proposal_id=2,
        role="current",
        seed=7,
        episode_return=-123.5,
        steps=124,
        terminated=True,
    )
    assert c.decode_result(c.encode_result(res)) == res


def test_states_and_actions_round_trip_in_rows():
    rows = [
        c.StateRow(10, 0, 4, np.array([0.1, -0.2, 0.3, 4.0])),
        c.StateRow(11, 2, 0, np.zeros(4)),
    ]
    msg = c.encode_states(rows)
    assert [d.label for d in msg.layout.dim][0] == "rows" and msg.layout.dim[1].size == 7
    back = c.decode_states(msg, obs_dim=4)
    assert [(r.episode_id, r.attempt, r.step) for r in back] == [(10, 0, 4), (11, 2, 0)]
    np.testing.assert_array_equal(back[0].obs, rows[0].obs)
    acts = [c.ActionRow(10, 0, 4, 1), c.ActionRow(11, 2, 0, 0)]
    assert c.decode_actions(c.encode_actions(acts)) == acts


def test_plant_info_and_layout_round_trip():
    info = c.PlantInfo(
        env_id="CartPole-v1", obs_dim=4, n_actions=2, max_episode_steps=500, reward_threshold=475.0
    )
    assert c.decode_plant_info(c.encode_plant_info(info)) == info
    layout = LifShape(4, 2).layout()
    assert c.decode_layout(c.encode_layout(layout)) == layout


def reason(fn, *args, **kw):
    with pytest.raises(c.ContractError) as err:
        fn(*args, **kw)
    return err.value.reason


def json_msg(text):
    m = String()
    m.data = text
    return m


def test_malformed_json_messages():
    good = json.loads(c.encode_request(request()).data)
    assert reason(c.decode_request, json_msg("{not json")) == "malformed_json"
    assert reason(c.decode_request, json_msg("[1, 2]")) == "malformed_json"
    assert (
        reason(c.decode_request, json_msg(json.dumps({**good, "theta": [1.0, float("nan")]})))
        == "non_finite"
    )
    assert reason(c.decode_request, c.encode_request(request()), n_params=4) == "wrong_size"
    assert reason(c.decode_request, json_msg(json.dumps({**good, "role": "boss"}))) == "bad_field"
    assert (
        reason(c.decode_request, json_msg(json.dumps({**good, "episode_id": "3"}))) == "bad_field"
    )
    assert reason(c.decode_request, json_msg(json.dumps({**good, "episode_id": 0}))) == "bad_field"
    assert reason(c.decode_request, json_msg(json.dumps({**good, "seed": True}))) == "bad_field"
    res = json.loads(c.encode_result(c.EpisodeResult(1, 0, 1, "proposal", 0, 1.0, 1)).data)
    assert (
        reason(c.decode_result, json_msg(json.dumps({**res, "episode_return": float("inf")})))
        == "non_finite"
    )
    assert reason(c.decode_result, json_msg(json.dumps({**res, "status": "maybe"}))) == "bad_field"
    info = json.loads(c.encode_plant_info(c.PlantInfo("X", 4, 2, None, None)).data)
    assert (
        reason(c.decode_plant_info, json_msg(json.dumps({**info, "contract_version": 99})))
        == "bad_version"
    )
    layout = LifShape(4, 2).layout()
    assert reason(c.decode_layout, json_msg(json.dumps({**layout, "n_params": 17}))) == "bad_layout"
    for blocks in ([1], [{"size": "x"}], [{"size": None}], [{"size": True}], [{"name": "W"}]):
        bad = json.dumps({**layout, "blocks": blocks})  # a dropped layout, not a crashed node
        assert reason(c.decode_layout, json_msg(bad)) == "bad_field", blocks


def array_msg(cls, rows, cols, data, offset=0):
    m = cls()
    m.layout.dim = [
        MultiArrayDimension(label="rows", size=rows, stride=rows * cols),
        MultiArrayDimension(label="f", size=cols, stride=cols),
    ]
    m.layout.data_offset = offset
    m.data = data
    return m


def test_malformed_state_and_action_arrays():
    assert (
        reason(c.decode_states, array_msg(Float64MultiArray, 1, 6, [0.0] * 6), obs_dim=4)
        == "wrong_size"
    )
    assert (
        reason(c.decode_states, array_msg(Float64MultiArray, 2, 7, [0.0] * 7), obs_dim=4)
        == "wrong_size"
    )
    assert (
        reason(
            c.decode_states,
            array_msg(Float64MultiArray, 1, 7, [1, 0, 0, 0, float("nan"), 0, 0]),
            obs_dim=4,
        )
        == "non_finite"
    )
    assert (
        reason(
            c.decode_states, array_msg(Float64MultiArray, 1, 7, [1.5, 0, 0, 0, 0, 0, 0]), obs_dim=4
        )
        == "bad_field"
    )
    assert (
        reason(c.decode_states, array_msg(Float64MultiArray, 1, 7, [0.0] * 7, offset=1), obs_dim=4)
        == "bad_layout"
    )
    assert reason(c.decode_states, Float64MultiArray(data=[0.0] * 7), obs_dim=4) == "bad_layout"
    assert reason(c.decode_actions, array_msg(Int64MultiArray, 1, 3, [1, 0, 0])) == "wrong_size"
    assert reason(c.decode_actions, array_msg(Int64MultiArray, 1, 4, [1, -1, 0, 0])) == "bad_field"


def test_contract_2_versions_seeds_and_strides():
    info = json.loads(c.encode_plant_info(c.PlantInfo("X", 4, 2, None, None)).data)
    assert info["contract_version"] == c.CONTRACT_VERSION == "2.0"
    for version, back in ((2, "2.0"), ("2.0", "2.0"), ("2.1", "2.1"), ("2.7", "2.7")):
        msg = json_msg(json.dumps({**info, "contract_version": version}))
        assert c.decode_plant_info(msg).contract_version == back
    for version in (1, "1.0", "1.1", 3, "3.0", "10.2"):  # another major version
        msg = json_msg(json.dumps({**info, "contract_version": version}))
        assert reason(c.decode_plant_info, msg) == "bad_version", version
    # a missing or malformed version is a mistyped field: dropped, it ends no run (issue #34)
    for version in ("2", "2.x", None, 2.0, True, "", [2, 0], -1):
        msg = json_msg(json.dumps({**info, "contract_version": version}))
        assert reason(c.decode_plant_info, msg) == "bad_field", version
    assert reason(c.decode_plant_info, json_msg("{}")) == "bad_field"
    missing = {k: v for k, v in info.items() if k != "contract_version"}
    assert reason(c.decode_plant_info, json_msg(json.dumps(missing))) == "bad_field"
    # a 1.x plant is told in one line what changed (the same list as docs/topics.md)
    try:
        c.decode_plant_info(json_msg(json.dumps({**info, "contract_version": "1.0"})))
    except c.ContractError as exc:
        line = c.version_refusal(exc)
    assert "\n" not in line and "'1.0'" in line and "2.0" in line
    assert all(change in line for change in c.CHANGES_FROM_1)
    for field, value in (("env_id", ""), ("seedable", "yes"), ("max_episode_steps", "500")):
        msg = json_msg(json.dumps({**info, field: value}))
        assert reason(c.decode_plant_info, msg) == "bad_field", field
    good = json.loads(c.encode_request(request()).data)
    top = {**good, "seed": c.SEED_LIMIT - 1}
    assert c.decode_request(json_msg(json.dumps(top))).seed == 2**32 - 1
    assert reason(c.decode_request, json_msg(json.dumps({**good, "seed": 2**32}))) == "bad_field"
    res = json.loads(c.encode_result(c.EpisodeResult(1, 0, 1, "proposal", 0, 1.0, 1)).data)
    assert reason(c.decode_result, json_msg(json.dumps({**res, "seed": 2**40}))) == "bad_field"
    # strides must be (rows x fields, fields); ids below 2^53
    assert c.decode_actions(array_msg(Int64MultiArray, 1, 4, [1, 0, 0, 0]))[0].episode_id == 1
    bad = array_msg(Int64MultiArray, 2, 4, [1, 0, 0, 0] * 2)
    bad.layout.dim[0].stride = 4
    assert reason(c.decode_actions, bad) == "bad_layout"
    big = array_msg(Int64MultiArray, 1, 4, [2**53, 0, 0, 0])
    assert reason(c.decode_actions, big) == "bad_field"
    states = c.encode_states([c.StateRow(1, 0, 0, np.zeros(4))])
    states.layout.dim[1].stride = 1
    assert reason(c.decode_states, states, obs_dim=4) == "bad_layout"
