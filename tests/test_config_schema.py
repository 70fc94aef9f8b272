"""Tables into dataclasses from their type hints: valid tables give what direct construction gives, and a
value of any other TOML type is refused naming its dotted key."""

import math
from dataclasses import dataclass, field

import pytest
from hypothesis import given
from hypothesis import strategies as st

from runtime.config_schema import SettingsError, field_docs, from_table, setting, table_keys


@dataclass(frozen=True)
class Inner:  # no setting(): every field is a key, checked by its type
    count: int = 3
    gain: float = 0.5
    on: bool = True


@dataclass(frozen=True)
class Outer:
    name: str = setting("a", "a name")
    rate_hz: float = setting(10.0, "a rate", unit="Hz", gt=0, le=100)
    tilt_rad: float = setting(
        math.radians(30.0), "tilt", unit="degrees", key="tilt_deg", from_file=math.radians
    )
    gains: tuple[float, float, float] = setting((1.0, 2.0, 3.0), "three gains")
    mode: str = setting("x", "the mode", choices=("x", "y"))
    path: str | None = setting(None, "a file", kind="path")
    inner: Inner = setting(default_factory=lambda: Inner(count=7), doc="nested")
    internal: int = 5  # not declared with setting(): not a key

    def __post_init__(self) -> None:
        if self.inner.count > 100 and self.rate_hz > 50:
            raise ValueError("Outer.inner.count/rate_hz: expected not both large")


# TOML values of each type, and a table of valid values for Outer
TOML_VALUES = {
    "bool": st.booleans(),
    "int": st.integers(-1000, 1000),
    "float": st.floats(-1e3, 1e3, allow_nan=False).filter(lambda v: v != int(v)),
    "str": st.sampled_from(["", " ", "z", "fast"]),
    "list": st.lists(st.integers(0, 3), max_size=2),
    "table": st.dictionaries(st.sampled_from(["q", "r"]), st.integers(), max_size=1),
}
ACCEPTS = {
    "name": {"str"},
    "rate_hz": {"int", "float"},
    "tilt_deg": {"int", "float"},
    "gains": set(),  # a list of exactly three numbers only
    "mode": set(),
    "path": {"str"},  # any but a blank one: see the known-answer cases
    "inner": {"table"},
}

numbers = st.floats(-1e3, 1e3, allow_nan=False) | st.integers(-1000, 1000)
valid = st.fixed_dictionaries(
    {},
    optional={
        "name": st.text(max_size=5),
        "rate_hz": st.floats(0.001, 100) | st.integers(1, 100),
        "tilt_deg": numbers,
        "gains": st.lists(numbers, min_size=3, max_size=3),
        "mode": st.sampled_from(["x", "y"]),
        "path": st.text(min_size=1, max_size=5).filter(str.strip),
        "inner": st.fixed_dictionaries(
            {}, optional={"count": st.integers(0, 50), "gain": numbers, "on": st.booleans()}
        ),
    },
)


@given(valid)
def test_a_valid_table_gives_what_direct_construction_gives(table):
    got = from_table(Outer, table, "outer")
    kw = {k: v for k, v in table.items() if k not in ("tilt_deg", "inner", "gains")}
    if "tilt_deg" in table:
        kw["tilt_rad"] = math.radians(float(table["tilt_deg"]))
    if "gains" in table:
        kw["gains"] = tuple(float(g) for g in table["gains"])
    if "rate_hz" in table:
        kw["rate_hz"] = float(table["rate_hz"])
    inner = {k: float(v) if k == "gain" else v for k, v in table.get("inner", {}).items()}
    kw["inner"] = Inner(**{"count": 7, **inner})  # defaults of the nested table: the field's default
    assert got == Outer(**kw)
    assert isinstance(got.rate_hz, float) and all(isinstance(g, float) for g in got.gains)


@given(st.sampled_from(sorted(ACCEPTS)), st.sampled_from(sorted(TOML_VALUES)), st.data())
def test_a_value_of_another_type_is_refused_naming_its_key(key, kind, data):
    if kind in ACCEPTS[key]:
        return
    value = data.draw(TOML_VALUES[kind])
    with pytest.raises(SettingsError) as err:
        from_table(Outer, {key: value}, "outer")
    assert str(err.value).startswith(f"outer.{key}: expected"), str(err.value)


@pytest.mark.parametrize(
    "table, message",
    [
        ({"rate_hz": 0}, "outer.rate_hz: expected a number > 0 (a rate (Hz)), got an integer 0"),
        ({"rate_hz": math.inf}, "outer.rate_hz: expected a finite number"),
        (
            {"tilt_rad": 0.1},
            "outer.tilt_rad: unknown key; expected one of gains, inner, mode, name, path, rate",
        ),
        ({"internal": 1}, "outer.internal: unknown key"),
        ({"gains": [1, 2]}, "outer.gains: expected 3 numbers (three gains)"),
        ({"gains": [1, True, 2]}, "outer.gains: expected an array of numbers"),
        ({"mode": "z"}, "outer.mode: expected one of 'x', 'y', got a string 'z'"),
        ({"path": "  "}, "outer.path: expected a non-empty path"),
        ({"inner": {"count": 1.5}}, "outer.inner.count: expected an integer, got a number 1.5"),
        ({"inner": {"cnt": 1}}, "outer.inner.cnt: unknown key; expected one of count, gain, on"),
        ({"inner": 3}, "outer.inner: expected a table, got an integer 3"),
        (
            {"inner": {"count": 101}, "rate_hz": 60},
            "outer: Outer.inner.count/rate_hz: expected not both large",
        ),
        ({"secret": "x"}, "outer.secret: never here; use a file"),
    ],
)
def test_errors_name_the_dotted_key_and_what_was_expected(table, message):
    with pytest.raises(SettingsError) as err:
        from_table(Outer, table, "outer", refused={"outer.secret": "never here; use a file"})
    assert str(err.value).startswith(message), str(err.value)


def test_keys_base_and_required_fields():
    assert list(table_keys(Outer)) == ["name", "rate_hz", "tilt_deg", "gains", "mode", "path", "inner"]
    assert field_docs(Outer)["rate_hz"] == "a rate (Hz)"
    base = Outer(name="b", inner=Inner(count=9, on=False))
    got = from_table(Outer, {"inner": {"gain": 2}}, "outer", base=base)
    assert got == Outer(name="b", inner=Inner(count=9, gain=2.0, on=False))

    @dataclass(frozen=True)
    class Needs:
        model: str = setting(doc="the model", kind="path")
        extra: list = field(default_factory=list)

    with pytest.raises(SettingsError, match="^needs.model: expected the model$"):
        from_table(Needs, {}, "needs")
    assert from_table(Needs, {"model": "m.onnx"}).model == "m.onnx"
