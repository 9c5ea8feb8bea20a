"""Property tests: arbitrary pixel lists and render bodies give 200 or a 4xx JSON error, never a 500."""

from __future__ import annotations

import json

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

_num = st.one_of(st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True))
_json = st.recursive(st.one_of(st.none(), st.booleans(), _num, st.text(max_size=5)),
                     lambda c: st.one_of(st.lists(c, max_size=4), st.dictionaries(st.text(max_size=4), c, max_size=3)),
                     max_leaves=12)
_fast = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@_fast
@given(pixels=st.one_of(st.lists(st.lists(_num, min_size=0, max_size=3), max_size=4), _json))
def test_pixels_never_500(post, pixels):
    r = post(pixels=json.dumps(pixels), outputs="local")
    assert r.status_code in (200, 422), r.text
    assert r.headers["content-type"].startswith("application/json")


@_fast
@given(change=st.dictionaries(st.sampled_from(["sky_code", "sun_code", "sun", "local_codes", "sun_visible",
                                               "sun_weight", "outputs", "encoding", "datetime", "latitude",
                                               "heading_deg"]),
                              _json, max_size=3))
def test_render_never_500(client, change):
    body = {"sky_code": [0.0] * 16, "sun_code": [0.0] * 45, "sun": None}
    body.update(change)
    r = client.post("/v1/render", content=json.dumps(body), headers={"content-type": "application/json"})
    assert r.status_code in (200, 422), r.text
