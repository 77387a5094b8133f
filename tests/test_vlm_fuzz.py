"""Hypothesis fuzz of the reply and usage parsers (`ttsjax.policy.vlm.parse`) and of `completion_of`: any
JSON-ish response (missing keys, wrong types, huge / negative / NaN numbers, nested garbage) or body bytes
(non-UTF-8 included) gives one of the documented, counted outcomes and never another exception; a valid
waypoint inside a reply is always found."""

import json
import math

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ttsjax.policy.vlm import parse
from ttsjax.policy.vlm.client import completion_of

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

numbers = st.one_of(st.integers(min_value=-(2 ** 70), max_value=2 ** 70), st.integers(), st.floats(),
                    st.booleans(), st.just(10 ** 400))
scalars = st.one_of(st.none(), numbers, st.text(max_size=20))
json_ish = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)), max_leaves=20)
usage_like = st.one_of(json_ish, st.fixed_dictionaries(
    {}, optional={"prompt_tokens": json_ish, "completion_tokens": json_ish, "total_tokens": json_ish}))
choice_like = st.one_of(json_ish, st.fixed_dictionaries({}, optional={
    "message": st.one_of(json_ish, st.fixed_dictionaries({}, optional={"content": json_ish}))}))
response_like = st.fixed_dictionaries({"choices": st.lists(choice_like, max_size=4)},
                                      optional={"usage": usage_like, "id": json_ish})
coord = st.floats(min_value=-50, max_value=50, allow_nan=False)
prose = st.text(alphabet=st.characters(blacklist_characters="{}[]()", blacklist_categories=("Cs",)), max_size=40)


@FUZZ
@given(usage_like)
def test_usage_is_an_in_range_count_or_a_counted_status(usage):
    u = parse.parse_usage(usage)
    assert u.status in parse.USAGE_STATUSES
    assert type(u.prompt) is int and type(u.completion) is int
    assert 0 <= u.prompt <= parse.USAGE_MAX and 0 <= u.completion <= parse.USAGE_MAX
    if u.status != "ok":
        assert u.prompt == u.completion == 0 and u.problem


@FUZZ
@given(st.integers(0, parse.USAGE_MAX), st.integers(0, parse.USAGE_MAX))
def test_valid_usage_is_kept_exactly(p, c):
    assert parse.parse_usage({"prompt_tokens": p, "completion_tokens": c, "total_tokens": p + c}) == \
        parse.Usage(p, c, "ok")


@FUZZ
@given(st.one_of(st.binary(max_size=200), json_ish.map(lambda o: json.dumps(o).encode()),
                 response_like.map(lambda o: json.dumps(o).encode())))
def test_body_is_a_response_or_malformed(body):
    try:
        out = parse.read_body(body)
    except parse.MalformedResponse:
        return
    assert isinstance(out, dict) and isinstance(out["choices"], list)


@FUZZ
@given(st.lists(response_like, max_size=3), st.integers(1, 4))
def test_completion_of_any_responses(responses, n):
    comp = completion_of(responses, n)
    assert len(comp.texts) == n and all(isinstance(t, str) for t in comp.texts)
    assert len(comp.tokens) == n and all(type(t) is int and t >= 0 for t in comp.tokens)
    usages = [parse.parse_usage(r.get("usage")) for r in responses]
    assert sum(comp.tokens) == sum(u.total for u in usages)  # every validated token lands on a candidate
    assert comp.prompt_tokens == sum(u.prompt for u in usages)
    for t in comp.texts:
        assert parse.parse_waypoint(t).reason in parse.REASONS


@FUZZ
@given(st.one_of(st.text(max_size=200), json_ish.map(json.dumps), st.binary(max_size=100).map(
    lambda b: b.decode("utf-8", "replace"))))
def test_waypoint_parser_gives_a_reason(text):
    r = parse.parse_waypoint(text)
    assert r.reason in parse.REASONS
    if r.reason == "ok":
        assert len(r.xyz) == 3 and all(math.isfinite(v) and abs(v) <= parse.CAP for v in r.xyz)
    else:
        assert r.xyz is None


@FUZZ
@given(coord, coord, coord, prose, prose, st.sampled_from(["plain", "nested", "fenced", "upper"]),
       st.dictionaries(st.sampled_from(["why", "note", "confidence"]), json_ish, max_size=2))
def test_a_valid_waypoint_inside_is_always_found(x, y, z, before, after, style, extra):
    obj = {"X": x, "Y": y, "Z": z} if style == "upper" else {"x": x, "y": y, "z": z}
    if style == "nested":
        obj = {"waypoint": obj}
    obj = {**extra, **obj}
    body = json.dumps(obj)
    text = f"{before}```json\n{body}\n```{after}" if style == "fenced" else f"{before}{body}{after}"
    r = parse.parse_waypoint(text)
    assert r.reason == "ok" and r.xyz == (x, y, z), (text, r)
    resp = {"choices": [{"message": {"content": text}}], "usage": {"prompt_tokens": 3, "completion_tokens": 1}}
    assert parse.parse_waypoint(completion_of([resp], 1).texts[0]).xyz == (x, y, z)


def test_a_keyed_waypoint_wins_over_a_number_list_elsewhere():
    """Found by the fuzz test above: a 3-number list under another key was taken before the nested waypoint."""
    r = parse.parse_waypoint('{"why": [0, 0, 0], "waypoint": {"x": 0.0, "y": 0.0, "z": 1.0}}')
    assert r.reason == "ok" and r.xyz == (0.0, 0.0, 1.0)
    assert parse.parse_waypoint('{"why": "ok", "waypoint": [1, 2, 3]}').xyz == (1.0, 2.0, 3.0)  # a list alone
    assert parse.parse_waypoint("[4, 5, 6]").xyz == (4.0, 5.0, 6.0)
