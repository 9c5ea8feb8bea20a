"""Schema-driven fuzz of the whole HTTP API with schemathesis (issue 7), in-process over ASGI (no network).

Every operation of the app's own OpenAPI schema gets generated requests, valid and invalid by the schema
(schemathesis' positive and negative modes), against a random-weight ``tiny`` engine; schemathesis adds a probe of
every undocumented method per path. Each answer must be no 5xx, have a documented status code, content type and
headers, and conform to the response schema; a request that breaks the schema must be refused with a 4xx.
``positive_data_acceptance`` is left out: the schema cannot say that ``image`` must be a decodable picture or
``pixels`` a JSON list, so schema-valid requests are legitimately 422.

Budget (EXAMPLES): about 2,000 cases in 80-90 s on two CPU cores shared with a renderer; most of the time is
hypothesis drawing the codes' floats. ``URBANLIGHT_FUZZ_SCALE=4`` runs four times as many.
"""

from __future__ import annotations

import os

import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.specs.openapi.checks import positive_data_acceptance

from service.main import create_app
from tests.client.helpers import random_settings

SCALE = float(os.environ.get("URBANLIGHT_FUZZ_SCALE", "1"))
EXAMPLES = {"/v1/estimate": int(800 * SCALE), "/v1/render": int(900 * SCALE), "other": int(100 * SCALE)}
"""Generated requests per operation: cheap multipart estimates (mostly refused images) get the most."""


def sendable_form(context, body) -> bool:
    """Keep the multipart bodies of /v1/estimate that reach the app as generated.

    Dropped: a text field that is empty (FastAPI reads an empty form field as an absent one, the HTML form convention
    documented in service/README.md, so ``fit=""`` means the default, not a bad enum value) or that is not a scalar
    (a null, list or object has no multipart form: the client leaves the field out, and the request is valid).
    """
    if context.operation is None or context.operation.path != "/v1/estimate" or not isinstance(body, dict):
        return True
    return all(k == "image" or (isinstance(v, (str, int, float)) and v != "") for k, v in body.items())


def fuzz_schema() -> schemathesis.BaseSchema:
    """The app's OpenAPI schema, bound to the app; schemathesis starts the app's lifespan once, in-process.

    Loaded when the module is collected: building the app loads no model (its lifespan does, at the first call).
    """
    app = create_app(random_settings(max_body_bytes=1_000_000, max_image_pixels=1_000_000, max_pixels_per_request=2,
                                     extra_qualities={"fast": "preset:tiny"}))
    s = schemathesis.openapi.from_asgi("/openapi.json", app)
    s.config.generation.update(modes=["positive", "negative"])
    s.hook("filter_body")(sendable_form)
    return s


schema = fuzz_schema()


def fuzz_settings(n: int):
    return settings(max_examples=n, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                           HealthCheck.data_too_large, HealthCheck.function_scoped_fixture])


def check(case) -> None:
    """No 5xx, documented statuses, content types and bodies; schema-invalid requests get a 4xx."""
    case.call_and_validate(excluded_checks=[positive_data_acceptance])


@schema.include(path="/v1/estimate").parametrize()
@fuzz_settings(EXAMPLES["/v1/estimate"])
def test_estimate(case):
    check(case)


@schema.include(path="/v1/render").parametrize()
@fuzz_settings(EXAMPLES["/v1/render"])
def test_render(case):
    check(case)


@schema.exclude(path=["/v1/estimate", "/v1/render"]).parametrize()
@fuzz_settings(EXAMPLES["other"])
def test_other_operations(case):
    check(case)
