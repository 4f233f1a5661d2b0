"""cantools decodes every frame the plant sends; "not available" is a DBC value, read as NaN."""

from __future__ import annotations

import math

import pytest

from plant import signals as sigdict
from plant.executive import Plant
from plant.link import can


@pytest.fixture(scope="module")
def shipped():
    return can.load_dbc(can.default_dbc_path())


@pytest.fixture(scope="module")
def measured() -> dict[str, float]:
    p = Plant("pc-2.0", noise=True, seed=3)
    p.reset()
    return p.step(500)


def test_every_measurement_frame_decodes_in_range_with_cantools(shipped, measured) -> None:
    assert math.isfinite(measured["t_coolant_c"])  # modelled, no longer NaN
    seen = set()
    for name, fields in can.measurement_frames(measured):
        msg = shipped.get_message_by_name(name)
        data = can.encode(name, fields, counter=1)
        decoded = msg.decode(data)  # choices decoded, scaled
        for sig in msg.signals:
            v = decoded[sig.name]
            if sig.name in sigdict.BY_NAME:
                seen.add(sig.name)
                assert not hasattr(v, "name"), (name, sig.name, v)  # a real value, not n/a
                assert sig.minimum - 1e-9 <= v <= sig.maximum + 1e-9, (sig.name, v)
                if sig.name == "t_coolant_c":
                    assert v == pytest.approx(measured["t_coolant_c"], abs=0.05)
    assert "t_coolant_c" in seen


def test_not_available_is_a_declared_value_and_reads_as_nan(shipped, measured) -> None:
    values = dict(measured, t_coolant_c=math.nan)
    (name, fields) = next((n, f) for n, f in can.measurement_frames(values) if "t_coolant_c" in f)
    data = can.encode(name, fields, counter=2)
    msg = shipped.get_message_by_name(name)
    raw = msg.decode(data, decode_choices=False, scaling=False)["t_coolant_c"]
    assert raw == (1 << msg.get_signal_by_name("t_coolant_c").length) - 1  # all ones
    got = msg.decode(data)["t_coolant_c"]
    assert got.name == can.NOT_AVAILABLE  # not 154.75 degC above the DBC maximum
    assert math.isnan(can.physical(msg.decode(data))["t_coolant_c"])
    assert "t_coolant_c" not in can.decode(msg.frame_id, data).values  # PlantClient: NaN
    assert f'VAL_ {msg.frame_id} t_coolant_c 4095 "not_available"' in can.dbc_string()
