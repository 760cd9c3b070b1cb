"""The browser harness itself: the network stops at loopback, and leaving it is seen."""

from tests.browser.conftest import is_loopback


def test_loopback_urls_are_told_apart():
    assert is_loopback("http://127.0.0.1:8000/docs")
    assert is_loopback("http://localhost/x") and is_loopback("http://[::1]:9/")
    assert is_loopback("data:image/png;base64,AAAA")
    assert not is_loopback("https://cdn.jsdelivr.net/npm/swagger-ui-dist@5/swagger-ui.css")
    assert not is_loopback("http://10.0.0.1/") and not is_loopback("http://example.com/")


def test_a_request_off_the_machine_is_aborted_and_recorded(page, outside_requests, live_service):
    page.goto(f"{live_service.url}/healthz")
    assert "ok" in page.content().lower()
    loaded = page.evaluate(
        """() => fetch('https://example.invalid/beacon').then(() => 'loaded', () => 'aborted')"""
    )
    assert loaded == "aborted"
    assert outside_requests == ["https://example.invalid/beacon"]
    outside_requests.clear()  # seen; the fixture would otherwise fail this test at teardown
