"""Property-based fuzz of the OpenAPI schema: no input makes the service answer 5xx, and every
answer matches the schema."""

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from schemathesis.specs.openapi.checks import positive_data_acceptance

from api.app import create_app

pytestmark = pytest.mark.usefixtures("ray_info")


@schemathesis.check
def valid_specs_accepted(ctx, response, case):
    """A schema-valid job spec is accepted unless its Idempotency-Key was used for another spec
    (refused with 422 by design, where the generic check expects 409), or it pairs a task with a
    planner that does not plan it, or asks a data split of a task with a fixed goal, or gives start
    states that do not fit the task (their size, pose bounds and joint limits are the task's: rules
    across fields that the schema does not state)."""
    if case.method == "POST" and case.path == "/jobs" and response.status_code == 422:
        err = response.json()["detail"][0]
        pairing = err["loc"] == ["body", "planner"] and "does not plan task" in err["msg"]
        pairing |= err["loc"] == ["body", "split"] and "has a fixed goal, so no data split" in err["msg"]
        pairing |= err["loc"] == ["body", "starts"] and "starts" in err["msg"]
        if err["loc"] != ["header", "Idempotency-Key"] and not pairing and not _is_negative(case):
            raise AssertionError(f"valid spec refused: {response.text}")


# The rule's checks across fields that its schema does not state (schemas/derive.py), and the
# service's answer for sources that are not there or do not go together.
DERIVE_RULES = (
    "weights for",
    "named twice",
    "weights must be",
    "true or false",
    "is a name",
    "is a number",
    "derive_refused",
)


@schemathesis.check
def valid_rules_accepted(ctx, response, case):
    """A schema-valid derive rule is answered with a version, a 404 for a source that does not
    exist (the fuzzed home is empty), or a 422 naming one of the rule's cross-field checks."""
    if case.method == "POST" and case.path == "/datasets/derive" and response.status_code == 422:
        if not _is_negative(case) and not any(r in response.text for r in DERIVE_RULES):
            raise AssertionError(f"valid rule refused: {response.text}")


def _is_negative(case) -> bool:
    return case.meta is not None and case.meta.generation.mode.is_negative


@pytest.fixture(scope="module")
def api_schema(tmp_path_factory):
    # A paused service (no job slots): fuzzed submissions are stored and queued, never run.
    app = create_app(tmp_path_factory.mktemp("fuzz"), max_running=0)
    with TestClient(app):  # runs the lifespan: database, Ray, job manager
        yield schemathesis.openapi.from_asgi("/openapi.json", app)


def operations():
    app = create_app("/nonexistent-home-for-schema-only")
    schema = schemathesis.openapi.from_dict(app.openapi())
    return [r.ok().label for r in schema.get_all_operations()]


@pytest.mark.parametrize("label", operations())
def test_no_server_errors(api_schema, label):
    op = next(r.ok() for r in api_schema.get_all_operations() if r.ok().label == label)

    @given(case=op.as_strategy())
    @settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    def check(case):
        if label == "POST /jobs":
            case.call_and_validate(excluded_checks=[positive_data_acceptance], additional_checks=[valid_specs_accepted])
        elif label == "POST /datasets/derive":
            case.call_and_validate(excluded_checks=[positive_data_acceptance], additional_checks=[valid_rules_accepted])
        else:
            case.call_and_validate()

    check()
