"""Every HTML page goes out under a strict Content-Security-Policy, and Chromium enforces it (issue 29).

The dashboard, /docs and /redoc run only scripts and style sheets that are
files of this server; nothing inline.  The last tests are the proof the
issue asks for: markup injected as if escaping had failed, into the page the
real server sends with its real policy, renders but its handler and its
script do not run, and Chromium reports each refusal.  The same page with the
policy header taken off runs both, so the payload is live and the policy is
what stops it.
"""

from __future__ import annotations

import base64
import json
import re
import time
from importlib.resources import files

import pytest
from fastapi.responses import HTMLResponse

from browser import CHROMIUM, Browser
from conftest import OPERATOR_TOKEN
from evohil.operator_client import OperatorClient
from server.api.limits import PAGE_CSP

PAGES = ("/", "/docs", "/redoc")
# What Chromium is told to report: each securitypolicyviolation event, before any page script runs
# (a DevTools script, which the page's policy does not govern).
WATCH_VIOLATIONS = (
    "window.violations = [];"
    " document.addEventListener('securitypolicyviolation', (e) => window.violations.push({directive: e.violatedDirective, blocked: e.blockedURI}));"
)
# As if a run's name reached the markup unescaped: an inline handler and an inline script, each leaving a mark if it ran.
INJECTED = '<img id="injected" src="/no-such-image" onerror="document.title = \'handler ran\'"><script>window.injectedScriptRan = true;</script>'


def directives(policy: str) -> dict[str, str]:
    return dict(part.strip().split(" ", 1) for part in policy.split(";"))


def test_every_html_page_carries_the_strict_policy_with_nothing_inline(api):
    for path in PAGES:
        page = api.client.get(path)
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        policy = directives(page.headers["content-security-policy"])
        assert "'unsafe-inline'" not in page.headers["content-security-policy"] and "'unsafe-eval'" not in page.headers["content-security-policy"]
        assert policy["script-src"] == "'self'" and policy["default-src"] == "'self'" and policy["object-src"] == "'none'"
        assert policy["frame-ancestors"] == "'none'" and policy["base-uri"] == "'none'" and policy["form-action"] == "'none'"
        # Nothing in the markup that the policy would block: every script and style sheet is a file.
        html = page.text
        assert not re.search(r"<script(?![^>]*\bsrc=)", html) and "<style" not in html, path
        assert not re.search(r"\s(on[a-z]+|style)\s*=", html), path
    for path in ("/", "/docs"):
        assert api.client.get(path).headers["content-security-policy"] == PAGE_CSP
    assert PAGE_CSP == ("default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
                        "frame-ancestors 'none'; base-uri 'none'; form-action 'none'; object-src 'none'")


def test_redoc_lets_styles_through_by_a_fresh_nonce_only(api):
    """ReDoc writes its styles into <style> elements: its page names a nonce, new on each response, instead of 'unsafe-inline'."""
    nonces = []
    for _ in range(2):
        page = api.client.get("/redoc")
        policy = directives(page.headers["content-security-policy"])
        (nonce,) = re.findall(r"'nonce-([^']+)'", policy["style-src"])
        assert policy["style-src"] == f"'self' 'nonce-{nonce}'" and policy["worker-src"] == "'self' blob:"
        assert {**policy, "style-src": "'self'", "worker-src": None} == {**directives(PAGE_CSP), "worker-src": None}  # the rest as every page's
        assert f'nonce="{nonce}"' in page.text and page.headers["cache-control"] == "no-store"
        nonces.append(nonce)
    assert nonces[0] != nonces[1] and len(nonces[0]) >= 16


def test_an_html_page_gets_the_policy_by_its_content_type_whatever_its_path_or_status(api):
    api.client.app.add_api_route("/an-html-error-page", lambda: HTMLResponse("<p>it broke</p>", status_code=500), include_in_schema=False)
    page = api.client.get("/an-html-error-page")
    assert page.status_code == 500 and page.headers["content-security-policy"] == PAGE_CSP
    # The server's own error pages are JSON, as every refusal is; the docs have no OAuth2 redirect page.
    for path in ("/docs/oauth2-redirect", "/static/web/no-such.js", "/static/docs/no-such.js"):
        missing = api.client.get(path)
        assert missing.status_code == 404 and missing.headers["content-type"] == "application/json", path


@pytest.mark.parametrize("name, media_type", [("dashboard.js", "text/javascript"), ("dashboard.css", "text/css"),
                                              ("swagger-init.js", "text/javascript"), ("redoc-init.js", "text/javascript")])
def test_the_pages_files_are_served_with_their_type_and_revalidated(api, name, media_type):
    served = api.client.get(f"/static/web/{name}")
    assert served.status_code == 200 and served.content == files("server").joinpath("web", name).read_bytes()
    assert served.headers["content-type"] == f"{media_type}; charset=utf-8" and served.headers["x-content-type-options"] == "nosniff"
    # No version in the name: the browser asks each time, and an unchanged file costs a 304.
    assert served.headers["cache-control"] == "no-cache"
    again = api.client.get(f"/static/web/{name}", headers={"If-None-Match": served.headers["etag"]})
    assert again.status_code == 304 and again.content == b""


# ---- in Chromium

needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium; .ci/run does)")


def watching_browser() -> Browser:
    browser = Browser()
    browser.page("Log.enable")  # the console's messages, the "violates the following Content Security Policy directive" ones among them
    browser.page("Page.addScriptToEvaluateOnNewDocument", {"source": WATCH_VIOLATIONS})
    return browser


def console_refusals(browser: Browser) -> list[str]:
    return [e["params"]["entry"]["text"] for e in browser.events if e.get("method") == "Log.entryAdded" and e["params"]["entry"]["source"] == "security"]


def next_event(browser: Browser, method: str, timeout: float = 20) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for event in browser.events:
            if event.get("method") == method:
                browser.events.remove(event)
                return event["params"]
        browser.send("Browser.getVersion")  # reads whatever Chromium sent meanwhile into browser.events
        time.sleep(0.05)
    raise AssertionError(f"no {method} in {timeout} s")


def open_with_injection(browser: Browser, server_url: str, fragment: str, keep_policy: bool) -> None:
    """Open the dashboard as the real server sends it, with INJECTED in its markup; its headers as sent, or without the CSP."""
    browser.page("Fetch.enable", {"patterns": [{"urlPattern": f"{server_url}/", "requestStage": "Response"}]})
    browser.js(f"location.href = {json.dumps(f'{server_url}/{fragment}')}")  # not Page.navigate: it would wait on the paused response
    paused = next_event(browser, "Fetch.requestPaused")
    sent = browser.page("Fetch.getResponseBody", {"requestId": paused["requestId"]})
    html = base64.b64decode(sent["body"]).decode() if sent["base64Encoded"] else sent["body"]
    # At the end of the body, where no script of the page writes: inside #status, the page's
    # refresh replaced it, sometimes before the image's load had failed.
    assert html.count("</body>") == 1
    html = html.replace("</body>", f'<div id="injection">{INJECTED}</div></body>')
    dropped = {"content-length"} | (set() if keep_policy else {"content-security-policy"})
    headers = [h for h in paused["responseHeaders"] if h["name"].lower() not in dropped]
    assert keep_policy == any(h["name"].lower() == "content-security-policy" and h["value"] == PAGE_CSP for h in headers)
    browser.page("Fetch.fulfillRequest", {"requestId": paused["requestId"], "responseCode": paused["responseStatusCode"],
                                          "responseHeaders": headers, "body": base64.b64encode(html.encode()).decode()})
    browser.page("Fetch.disable")


@needs_chromium
def test_the_dashboard_and_both_docs_pages_render_under_the_policy_with_no_refusal(live_server):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    run = op.create_run({"name": "under the policy", "ga": {"population_size": 4, "generations": 2}, "noise": "off"})
    with watching_browser() as browser:
        browser.open(f"{live_server.url}/#token={OPERATOR_TOKEN}&run={run['id']}")
        # dashboard.js ran and fetched the run; dashboard.css applied (the header's dark background).
        assert browser.wait_for(f"!!document.querySelector('#runs tr.run.selected[data-run=\"{run['id']}\"]') && !!document.querySelector('#run-state')")
        assert browser.text("#run-state") == "running"
        assert browser.js("getComputedStyle(document.querySelector('header')).backgroundColor") == "rgb(29, 35, 43)"
        assert browser.js("getComputedStyle(document.querySelector('main > div > section + section')).marginTop") == "16px"
        assert browser.js("window.violations") == [] and console_refusals(browser) == []

    with watching_browser() as browser:
        browser.open(f"{live_server.url}/docs")
        # Swagger UI drew the operations from /openapi.json, with its own style sheet.
        assert browser.wait_for("[...document.querySelectorAll('.opblock-summary-path')].some((e) => e.textContent.includes('/api/v1/leases/{lease_id}/result'))")
        assert browser.wait_for("[...document.querySelectorAll('.opblock-summary-description')].some((e) => e.textContent === 'Create and start a run')")
        assert browser.js("getComputedStyle(document.querySelector('.swagger-ui .opblock-summary-method')).color") == "rgb(255, 255, 255)"
        # Try it out: the request goes to this origin (connect-src 'self') and its answer is shown.
        browser.click("#operations-meta-healthz .opblock-summary-control")
        browser.click("#operations-meta-healthz .try-out__btn")
        browser.click("#operations-meta-healthz .execute")
        assert browser.wait_for("(e => e && e.textContent.includes('store_reachable'))(document.querySelector('#operations-meta-healthz .responses-wrapper .microlight'))")
        assert browser.js("window.violations") == [] and console_refusals(browser) == []

    with watching_browser() as browser:
        browser.open(f"{live_server.url}/redoc")
        assert browser.wait_for("(h => h && h.textContent.startsWith('evohil'))(document.querySelector('h1'))", what="ReDoc's title")
        assert browser.wait_for("document.body.innerText.includes('Create and start a run')")
        # ReDoc's styles applied (through the nonce): its menu is laid out beside the content, not above it.
        assert browser.js("getComputedStyle(document.querySelector('.menu-content')).position") in ("sticky", "fixed")
        time.sleep(1)  # the search worker and the sidebar's logo come after the first render
        # The one refusal: ReDoc's sidebar asks for Redocly's logo from its CDN, hard-coded in the bundle.
        # The policy keeps that request from leaving the lab PC; ReDoc then shows the link without it.
        assert browser.js("window.violations") == [{"directive": "img-src", "blocked": "https://cdn.redoc.ly/redoc/logo-mini.svg"}]
        assert [text for text in console_refusals(browser) if "cdn.redoc.ly" not in text] == []


@needs_chromium
@pytest.mark.parametrize("keep_policy", [True, False], ids=["with the policy", "without it"])
def test_an_injected_inline_handler_and_script_in_the_served_page_do_not_run(live_server, keep_policy):
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    run = op.create_run({"name": "injected", "ga": {"population_size": 4, "generations": 2}, "noise": "off"})
    with watching_browser() as browser:
        open_with_injection(browser, live_server.url, f"#token={OPERATOR_TOKEN}&run={run['id']}", keep_policy)
        # The page works either way: its own script is a file of this server.
        assert browser.wait_for(f"!!document.querySelector('#runs tr.run[data-run=\"{run['id']}\"]')")
        # The injected image is in the page and its load failed, so its onerror had its chance.
        assert browser.wait_for("(i => i && i.complete && i.naturalWidth === 0)(document.getElementById('injected'))")
        if keep_policy:
            time.sleep(0.5)
            assert browser.js("document.title") == "evohil — runs" and browser.js("window.injectedScriptRan") is None
            refused = {v["directive"] for v in browser.js("window.violations")}
            assert refused == {"script-src-elem", "script-src-attr"}
            assert any("script-src 'self'" in text for text in console_refusals(browser))
        else:  # the control: the same payload, with no policy, runs
            assert browser.wait_for("document.title === 'handler ran'") and browser.js("window.injectedScriptRan") is True
            assert browser.js("window.violations") == []


@needs_chromium
def test_a_run_name_written_as_markup_would_not_run_its_handler(live_server):
    """The page writes a run's name as text; were some renderer to write it as markup, the policy still stops its handler."""
    payload = "<img src=/no-such-image onerror=\"document.title = 'handler ran'\">"
    op = OperatorClient(live_server.url, OPERATOR_TOKEN)
    run = op.create_run({"name": payload, "ga": {"population_size": 4, "generations": 2}, "noise": "off"})
    cell = f"document.querySelector('#runs tr.run[data-run=\"{run['id']}\"] td:nth-child(2)')"
    with watching_browser() as browser:
        browser.open(f"{live_server.url}/#token={OPERATOR_TOKEN}")
        assert browser.wait_for(f"{cell} && {cell}.textContent") == payload
        assert browser.js(f"{cell}.querySelector('img')") is None  # escaped, as the page does it
        # The renderer that forgot to escape.
        browser.js(f"{cell}.innerHTML = {cell}.textContent")
        assert browser.wait_for("window.violations.length") and browser.js("window.violations") == [{"directive": "script-src-attr", "blocked": "inline"}]
        assert browser.js("document.title") == "evohil — runs"
