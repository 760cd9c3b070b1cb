"""Assertions shared by the API tests."""


def assert_problem(response, status: int, *fragments: str) -> dict:
    """The response is a problem+json with ``status`` whose detail mentions ``fragments``."""
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    body = response.json()
    assert {"type", "title", "status", "detail"} <= body.keys()
    assert body["status"] == status
    for fragment in fragments:
        assert fragment.lower() in (body["detail"] + str(body.get("errors", ""))).lower(), body
    return body
