"""Access control on a shared network (issue: reliability and security).

A router started with a user dictionary and the bench's policy lets in only
known services, and each may publish and subscribe only what the wiring gives
it: only the operator's set-points arrive, only the plant's frames, and the
controllers never receive the ground truth.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from common import topics
from common.codec import decode, encode
from common.messages import Frame, GroundTruth, Header, Injection
from common.security import SERVICE_USERS, access_policy, read_users, write_users
from common.zenoh_conf import ZenohOptions, build_config
from valvebench.runner import run_inproc
from valvebench.zenoh_run import free_ports, run_zenoh

from helpers import assert_same_columns, short_scenario, wait_until

BENCH = "secure"


@pytest.fixture
def secure_router(tmp_path: Path):
    import zenoh

    users = write_users(tmp_path / "users.txt")
    (port,) = free_ports(1)
    endpoint = f"tcp/127.0.0.1:{port}"
    router = zenoh.open(build_config(ZenohOptions(mode="router", listen=(endpoint,),
                                                  users_file=str(tmp_path / "users.txt"),
                                                  access_control=access_policy(BENCH))))
    try:
        yield endpoint, users
    finally:
        router.close()


def session(endpoint: str, user: str | None, password: str | None):
    import zenoh

    return zenoh.open(build_config(ZenohOptions(mode="client", connect=(endpoint,), user=user, password=password,
                                                extra={"connect/timeout_ms": "2000"})))


def listen(sess, key: str) -> tuple[list[bytes], object]:
    got: list[bytes] = []
    return got, sess.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))


def test_a_session_without_or_with_wrong_credentials_cannot_connect(secure_router) -> None:
    import zenoh

    endpoint, users = secure_router
    with pytest.raises(zenoh.ZError):
        session(endpoint, None, None)
    with pytest.raises(zenoh.ZError):
        session(endpoint, "operator", "not-the-password")
    session(endpoint, "operator", users["operator"]).close()


def _until_allowed_arrives(send, got: list[bytes], allowed: str, timeout_s: float = 30.0) -> list[str]:
    """Call ``send()`` (the forbidden publication, then the allowed one) every 0.1 s until a
    message from ``allowed`` has arrived (the routes of new sessions take a moment, longer on a
    loaded machine), then listen 0.5 s more; the senders of what arrived."""
    def senders() -> list[str]:
        return [decode(data).header.sender for data in got]

    assert wait_until(lambda: send() or allowed in senders(), timeout_s), f"nothing from {allowed} arrived"
    time.sleep(0.5)
    return senders()


def test_only_the_operator_s_set_points_arrive(secure_router) -> None:
    endpoint, users = secure_router
    cpu1 = session(endpoint, "cpu1", users["cpu1"])
    operator = session(endpoint, "operator", users["operator"])
    viewer = session(endpoint, "viewer", users["viewer"])
    got, sub = listen(cpu1, topics.key(BENCH, "injection"))

    def send() -> None:
        for who, sess in (("viewer", viewer), ("operator", operator)):
            sess.put(topics.key(BENCH, "injection"),
                     encode(Injection(header=Header(sender=who), quantity="lift_m", value=7e-3)))

    senders = _until_allowed_arrives(send, got, "operator")
    assert set(senders) == {"operator"}, senders  # the viewer's, sent first each time, never
    for s in (cpu1, operator, viewer):
        s.close()


def test_only_the_plant_publishes_frames_and_controllers_never_get_the_truth(secure_router) -> None:
    endpoint, users = secure_router
    plant = session(endpoint, "plant", users["plant"])
    operator = session(endpoint, "operator", users["operator"])
    cpu2 = session(endpoint, "cpu2", users["cpu2"])
    viewer = session(endpoint, "viewer", users["viewer"])
    frames_at_cpu2, sub1 = listen(cpu2, topics.key(BENCH, "frame"))
    truth_at_cpu2, sub2 = listen(cpu2, topics.key(BENCH, "truth"))
    truth_at_viewer, sub3 = listen(viewer, topics.key(BENCH, "truth"))
    zeros = np.zeros(5)

    def frame(who: str) -> Frame:
        return Frame(header=Header(sender=who), tick0=0, rpm=1200.0, cycle0=0, lift_m=zeros, coil1_a=zeros,
                     coil2_a=zeros, supply_pa=zeros, crank_abs_deg=zeros, solenoids=zeros.astype(np.uint8))

    truth = GroundTruth(header=Header(sender="plant"), cycle=0, t1_tick=0, lift_m=9e-3, area_m_s=0.0, open_s=0.0,
                        peak_s=0.0, dwell_s=0.0, close_s=0.0, seat_s=0.0, seat_speed_m_s=0.0, zeta_open=0.95,
                        zeta_close=1.0, delta1_s=3.5e-3, delta2_s=1e-3, delta1_off_s=1.8e-3, oil_temp_c=40.0,
                        supply_pa=5.5e5, rpm=1200.0, interlock_trips=0)

    def send() -> None:
        operator.put(topics.key(BENCH, "frame"), encode(frame("operator")))
        plant.put(topics.key(BENCH, "frame"), encode(frame("plant")))
        plant.put(topics.key(BENCH, "truth"), encode(truth))

    assert set(_until_allowed_arrives(send, frames_at_cpu2, "plant")) == {"plant"}  # not the operator's
    assert wait_until(lambda: truth_at_viewer, 30)  # the truth reaches the viewer
    assert truth_at_cpu2 == []  # and never a controller
    for s in (plant, operator, cpu2, viewer):
        s.close()


def test_a_whole_bench_runs_through_the_secured_router(secure_router, tmp_path: Path) -> None:
    endpoint, users = secure_router
    scenario, arg = short_scenario(tmp_path, cycles=70)
    result = run_zenoh(scenario, arg, frame_ticks=250, bench_id=BENCH, router=endpoint, log_dir=str(tmp_path),
                       credentials=users)
    assert_same_columns(result.cycles, run_inproc(scenario).cycles)


def test_the_policy_follows_the_wiring_table() -> None:
    policy = access_policy(BENCH)
    assert policy["default_permission"] == "deny"
    by_user = {p["subjects"][0].removeprefix("subject-"): set(p["rules"]) for p in policy["policies"]}
    assert set(by_user) == set(SERVICE_USERS)
    assert "pub-injection-operator" in by_user["operator"]
    assert not any("pub-injection" in r for user in SERVICE_USERS if user != "operator" for r in by_user[user])
    assert "sub-truth" not in by_user["cpu1"] and "sub-truth" not in by_user["cpu2"]
    assert "pub-frame-plant" in by_user["plant"]


def test_credentials_file_round_trips_and_malformed_lines_are_refused(tmp_path: Path) -> None:
    users = write_users(tmp_path / "u.txt")
    assert read_users(tmp_path / "u.txt") == users and set(users) == set(SERVICE_USERS)
    (tmp_path / "bad.txt").write_text("plant:pw\nnocolon\n")
    with pytest.raises(ValueError, match="bad.txt:2"):
        read_users(tmp_path / "bad.txt")
