"""Campaign file validation: every problem named with its key and reason."""

from __future__ import annotations

import pytest

from calibrate import campaign as C
from plant.errors import ConfigError

MINIMAL = """
[campaign]
name = "t"
seed = 3

[factors.soi_deg]
low = -2
high = 10

[factors.egr_pct]
low = 0
high = 50
"""


def test_minimal_campaign_loads_with_defaults() -> None:
    camp = C.loads(MINIMAL)
    assert camp.campaign.name == "t"
    assert camp.campaign.seed == 3
    assert camp.plant.model == "pc-2.0"
    assert camp.plant.address == "embedded"
    assert set(camp.factors) == {"soi_deg", "egr_pct"}
    assert len(camp.source_hash) == 64


def test_hash_changes_with_text() -> None:
    assert C.loads(MINIMAL).source_hash != C.loads(MINIMAL + "\n# x\n").source_hash


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        ("[factors.rail_bar]\nlow = 900\nhigh = 500\n", "factors.rail_bar"),
        ("[factors.rail_bar]\nlow = 500\nhigh = 900\nstep = 300\n", "does not divide"),
        ("[factors.bogus_x]\nlow = 0\nhigh = 1\n", "bogus_x"),
        (
            "[[constraints]]\ncoefficients = {vgt_pct = 1.0}\nupper = 90\n",
            "unknown factor 'vgt_pct'",
        ),
        ("[[constraints]]\ncoefficients = {egr_pct = 1.0}\n", "upper"),
        ("[plant]\naddress = 'tcp://x'\n", "plant.address"),
        ("[plant]\nclock = 'slow'\n", "plant.clock"),
        ("[[limits]]\nsignal = 't_exh_c'\nwarn_high = 800\nhard_high = 700\n", "warn_high"),
        ("[bench]\nsettle_s = -1\n", "bench.settle_s"),
        ("[surprise]\nx = 1\n", "surprise"),
    ],
)
def test_bad_campaigns_name_the_key(extra: str, needle: str) -> None:
    with pytest.raises(ConfigError) as info:
        C.loads(MINIMAL + extra, source="c.toml")
    text = str(info.value) + " | " + " | ".join(info.value.problems)
    assert needle in text
    assert "c.toml" in str(info.value)


def test_all_problems_reported_at_once() -> None:
    bad = MINIMAL + "[bench]\nsettle_s = -1\nwindow_s = 0\n"
    with pytest.raises(ConfigError) as info:
        C.loads(bad)
    assert len(info.value.problems) == 2


def test_invalid_toml_is_config_error() -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        C.loads("[campaign\nname=1")


def test_missing_file(tmp_path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        C.load_file(tmp_path / "nope.toml")
