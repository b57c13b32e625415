import pytest

from companion.mission import MissionStateMachine, State, TransitionError


def test_nominal_mission_path():
    m = MissionStateMachine("d1")
    for event, state in [
        ("start", State.PREFLIGHT),
        ("ready", State.TAKEOFF),
        ("airborne", State.COVER),
        ("complete", State.RETURNING),
        ("landed", State.LANDED),
    ]:
        assert m.fire(event) == state
    assert [h[1] for h in m.history] == [
        State.PREFLIGHT,
        State.TAKEOFF,
        State.COVER,
        State.RETURNING,
        State.LANDED,
    ]


@pytest.mark.parametrize(
    "action,expected", [("rtl", State.RETURNING), ("land", State.LANDING), ("hold", State.HOLDING)]
)
def test_abort_from_cover_goes_to_configured_state(action, expected):
    m = MissionStateMachine("d1", state=State.COVER)
    assert m.fire(f"abort:{action}") == expected
    assert m.airborne


def test_abort_on_the_ground_changes_nothing():
    m = MissionStateMachine("d1")
    assert m.fire("abort:rtl") == State.IDLE
    assert not m.airborne


def test_invalid_events_are_refused():
    m = MissionStateMachine("d1")
    with pytest.raises(TransitionError):
        m.fire("airborne")
    with pytest.raises(TransitionError):
        m.fire("abort:explode")
    assert m.state == State.IDLE


def test_low_battery_returns():
    m = MissionStateMachine("d1", state=State.COVER)
    assert m.fire("low_battery") == State.RETURNING
    assert m.fire("landed") == State.LANDED
    assert m.fire("start") == State.PREFLIGHT
