"""Hostile option values refused where they enter (the options model, the options JSON,
the CLI), and the API's JSON encoder that never fails on a stored value."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
import typing
from pathlib import Path

import pytest
from pydantic import ValidationError

from service.encoding import SafeJSONResponse, json_safe
from service.option_parsing import parse_options, parse_options_json
from service.problems import Problem
from solver import SolverOptions

ROOT = Path(__file__).resolve().parents[1]
DUBROVNIK = ROOT / "tests" / "data" / "fixture-gtsam-dubrovnik-3-7-pre.txt.bz2"
FLOAT_FIELDS = [n for n, f in SolverOptions.model_fields.items() if f.annotation is float]
INT_FIELDS = [n for n, f in SolverOptions.model_fields.items() if f.annotation is int]
INDEX_FIELDS = [n for n, f in SolverOptions.model_fields.items()
                if f.annotation == tuple[int, ...]]
NON_FINITE = [float("inf"), float("-inf"), float("nan"), "inf", "Infinity", "NaN", "1e999"]


def refused_fields(values: dict) -> list[str]:
    with pytest.raises(ValidationError) as err:
        SolverOptions.model_validate(values)
    return [".".join(str(p) for p in e["loc"]) for e in err.value.errors()]


def problem_of(call, *args) -> Problem:
    with pytest.raises(Problem) as caught:
        call(*args)
    assert caught.value.status == 422
    return caught.value


@pytest.mark.parametrize("field", FLOAT_FIELDS)
@pytest.mark.parametrize("value", NON_FINITE, ids=repr)
def test_every_float_option_refuses_non_finite_values(field, value):
    assert refused_fields({field: value}) == [field]


def test_every_int_option_has_an_upper_bound():
    for name in INT_FIELDS:
        assert refused_fields({name: 10 ** 30}) == [name], name


@pytest.mark.parametrize(("values", "field"), [
    ({"observation_sigma_px": 1e-200}, "observation_sigma_px"),
    ({"observation_sigma_px": 1e200}, "observation_sigma_px"),
    ({"function_tolerance": 2.0}, "function_tolerance"),
    ({"parameter_tolerance": 5.0}, "parameter_tolerance"),
    ({"relative_gradient_tolerance": 1.5}, "relative_gradient_tolerance"),
    ({"min_relative_decrease": 1.0}, "min_relative_decrease"),
    ({"min_trust_region_radius": 1e20}, "min_trust_region_radius"),
    ({"min_lm_diagonal": 1e33}, "max_lm_diagonal"),
    ({"device": "opencl:\ud800:x"}, "device"),
    ({"device": "opencl:0:" + "x" * 10_000}, "device"),
    ({"loss": "huber:" + "1" * 10_000}, "loss"),
])
def test_out_of_range_options_are_refused_naming_the_field(values, field):
    assert refused_fields(values) == [field]


def test_bounds_keep_the_defaults_and_ordinary_values():
    SolverOptions()
    SolverOptions(function_tolerance=1.0, parameter_tolerance=1e-12, observation_sigma_px=0.5,
                  min_trust_region_radius=1e-3, initial_trust_region_radius=1.0,
                  device="opencl:0:pthread-AMD EPYC 9B45", min_linear_iterations=10)


@pytest.mark.parametrize("text", ['{"function_tolerance": Infinity}',
                                  '{"function_tolerance": NaN}',
                                  '{"function_tolerance": -Infinity}',
                                  '{"function_tolerance": 1e999}'])
def test_options_json_refuses_non_finite_numbers(text):
    problem = problem_of(parse_options_json, text)
    assert [e["field"] for e in problem.extra["errors"]] == ["function_tolerance"]
    assert "finite" in problem.detail


@pytest.mark.parametrize("value", ["inf", "Infinity", "nan", "1e999", "-inf"])
def test_query_options_refuse_non_finite_numbers(value):
    problem = problem_of(parse_options, {"max_wall_time_s": value})
    assert [e["field"] for e in problem.extra["errors"]] == ["max_wall_time_s"]


@pytest.mark.parametrize("digits", [25, 4000, 5000, 60_000])
def test_options_json_refuses_oversized_integers_cheaply(digits):
    text = '{"max_iterations": ' + "9" * digits + "}"
    start = time.process_time()
    problem = problem_of(parse_options_json, text)
    assert time.process_time() - start < 0.05
    assert [e["field"] for e in problem.extra["errors"]] == ["max_iterations"]
    assert "too large" in problem.detail


@pytest.mark.parametrize("text", ["[" * 30_000, '{"loss": ' + "[" * 30_000 + "}",
                                  '{"loss": ' + '{"a": ' * 20_000 + "1" + "}" * 20_000 + "}",
                                  "[" * 60_000 + "]" * 60_000])
def test_options_json_refuses_deep_nesting_cheaply(text):
    start = time.process_time()
    problem = problem_of(parse_options_json, text)
    assert time.process_time() - start < 0.05
    assert "nested" in problem.detail
    assert [e["field"] for e in problem.extra["errors"]] == ["options"]


def test_brackets_inside_strings_are_not_nesting():
    problem = problem_of(parse_options_json, '{"loss": "' + "[" * 1000 + '"}')
    assert [e["field"] for e in problem.extra["errors"]] == ["loss"]


@pytest.mark.parametrize(("text", "needle"), [
    ("{max_iterations: 3}", "not valid JSON"), ("[1, 2]", "JSON object"),
    ('"hello"', "JSON object"), ("NaN", "JSON object"), ('{"a": 1', "not valid JSON")])
def test_options_json_that_is_not_an_object_is_a_clear_422(text, needle):
    problem = problem_of(parse_options_json, text)
    assert needle in problem.detail and problem.detail.endswith(".")
    assert [e["field"] for e in problem.extra["errors"]] == ["options"]


def test_cli_refuses_non_finite_option_naming_the_field():
    done = subprocess.run([sys.executable, "-m", "solver", "solve", str(DUBROVNIK),
                           "--function-tolerance", "inf"], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 2
    assert "function_tolerance" in done.stderr and "finite" in done.stderr
    assert "Traceback" not in done.stderr


def test_json_safe_turns_what_json_cannot_carry_into_null_or_escaped_text():
    value = {"a": float("inf"), "b": [float("nan"), 1.5, "ok"], "c\ud800": "x\udfff",
             "d": {"e": -float("inf")}, "f": True, "g": None, "h": 3}
    safe = json_safe(value)
    assert safe == {"a": None, "b": [None, 1.5, "ok"], "c\\ud800": "x\\udfff",
                    "d": {"e": None}, "f": True, "g": None, "h": 3}
    json.dumps(safe, allow_nan=False, ensure_ascii=False).encode("utf-8")


def test_safe_response_renders_what_the_plain_one_cannot():
    body = json.loads(SafeJSONResponse({"x": math.inf, "s": "\ud800"}).body)
    assert body == {"x": None, "s": "\\ud800"}
    assert SafeJSONResponse({"x": 1.0}).body == b'{"x":1.0}'


def test_every_option_type_is_covered():
    covered = set(FLOAT_FIELDS) | set(INT_FIELDS) | set(INDEX_FIELDS)
    for name, field in SolverOptions.model_fields.items():
        if name not in covered:
            assert field.annotation in (bool, str) or typing.get_origin(
                field.annotation) is typing.Literal, name


@pytest.mark.parametrize("field", INDEX_FIELDS)
def test_index_lists_parse_from_text_and_refuse_what_is_not_an_index(field):
    assert getattr(SolverOptions.model_validate({field: "3, 1,1"}), field) == (1, 3)
    assert getattr(SolverOptions.model_validate({field: [7, 2]}), field) == (2, 7)
    assert getattr(SolverOptions.model_validate({field: ""}), field) == ()
    for bad in ([-1], "0,x", [1.5], ["a"]):
        assert refused_fields({field: bad})[0].startswith(field)
