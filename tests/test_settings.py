import math

import pytest

from rockpipe.dem.settings import ContactLaw, ImpactSettings, SampleSettings
from rockpipe.errors import InputError


def test_defaults_are_the_papers_table_1():
    s = SampleSettings()
    s.validate()
    assert s.contact.shear_modulus == 40e9 and s.contact.poisson_ratio == 0.25
    assert s.contact.friction_deg == 30.0 and s.contact.density == 2650.0
    r_min, r_max = s.radius_bounds
    assert (r_min + r_max) / 2 == pytest.approx(0.3)
    assert (r_max / r_min) ** 2 == pytest.approx(10.0)  # 2D masses go as r^2
    assert s.depth == pytest.approx(12.5 * 0.3)


def test_timestep_is_a_fraction_of_the_rayleigh_time():
    s = SampleSettings()
    r = s.radius_bounds[0]
    c = s.contact
    t_r = math.pi * r * math.sqrt(c.density / c.shear_modulus) / (0.1631 * c.poisson_ratio + 0.8766)
    assert s.timestep() == pytest.approx(0.15 * t_r)
    assert 1.5e-5 < s.timestep() < 2.5e-5


@pytest.mark.parametrize("kwargs, parameter, allowed", [
    ({"radius_ratio": 0.3}, "radius_ratio", "[0.5, 5.0]"),
    ({"radius_ratio": 6}, "radius_ratio", "[0.5, 5.0]"),
    ({"angle_deg": 90}, "angle_deg", "[0.0, 90.0)"),
    ({"angle_deg": -1}, "angle_deg", "[0.0, 90.0)"),
    ({"speed": 0}, "speed", "(0.0, 200.0]"),
    ({"speed": float("nan")}, "speed", "(0.0, 200.0]"),
    ({"point": -2}, "point", ">= 0"),
])
def test_bad_impact_input_names_parameter_and_range(kwargs, parameter, allowed):
    with pytest.raises(InputError) as err:
        ImpactSettings(**kwargs).validate()
    assert parameter in str(err.value) and allowed in str(err.value)
    assert err.value.parameter.startswith(parameter)


@pytest.mark.parametrize("kwargs, parameter", [
    ({"mean_radius": -0.3}, "mean_radius"),
    ({"grain_shape": "cube"}, "grain_shape"),
    ({"generation_friction_deg": 95}, "generation_friction_deg"),
    ({"aspect_ratio_range": (2.0, 1.5)}, "aspect_ratio_range[1]"),
    ({"contact": ContactLaw(restitution=1.5)}, "restitution"),
    ({"contact": ContactLaw(poisson_ratio=0.7)}, "poisson_ratio"),
    ({"generation_rolling_friction": -0.1}, "generation_rolling_friction"),
    ({"bedrock_depth_ratio": 0.2}, "bedrock_depth_ratio"),
    ({"bedrock_depth_ratio": 13.0}, "bedrock_depth_ratio"),  # deeper than the bed (H = 12.5 R_m)
])
def test_bad_sample_input_names_parameter(kwargs, parameter):
    with pytest.raises(InputError, match=parameter.replace("[", r"\[").replace("]", r"\]")):
        SampleSettings(**kwargs).validate()


def test_incident_velocity_follows_eqs_6_7():
    vx, vy = ImpactSettings(speed=10.0, angle_deg=30.0).incident_velocity
    assert vx == pytest.approx(5.0) and vy == pytest.approx(-10 * math.cos(math.radians(30)))


def test_settings_round_trip_through_dict():
    s = SampleSettings(grain_shape="clump", seed=4, contact=ContactLaw(restitution=0.5))
    assert SampleSettings.from_dict(s.to_dict()) == s
    b = SampleSettings(bedrock_depth_ratio=3.0, generation_rolling_friction=0.2)
    assert SampleSettings.from_dict(b.to_dict()) == b


def test_bedrock_range_names_the_bed_depth():
    with pytest.raises(InputError, match=r"bedrock_depth_ratio.*\[0.5, 6.0\]"):
        SampleSettings(depth_ratio=6.0, bedrock_depth_ratio=7.0).validate()
    SampleSettings(depth_ratio=6.0, bedrock_depth_ratio=6.0).validate()  # the whole bed: allowed


def test_older_sample_settings_without_the_new_keys_still_load():
    data = SampleSettings().to_dict()
    del data["bedrock_depth_ratio"], data["generation_rolling_friction"]
    s = SampleSettings.from_dict(data)
    assert s.bedrock_depth_ratio is None and s.generation_rolling_friction == 0.0
