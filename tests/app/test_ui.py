"""The /ui page in a real browser (Debian's Chromium driven by Playwright) against a real
`barkid serve`: identify, trees, enroll and a bulk job, each through the page's own /v1 calls.

With BARKID_UI_SCREENSHOTS=<dir> every page is also saved as <dir>/<page>-phone.png (390×844) and
<dir>/<page>-desktop.png (1280×900); `docs/ui/` holds the ones docs/api.md shows.
"""

from __future__ import annotations

import os
import shutil
import zipfile
from pathlib import Path

import httpx
import pytest

from tests.app.conftest import NEVER_ENROLLED, assert_problem, photos_of, split

playwright_sync = pytest.importorskip("playwright.sync_api")

PHONE = {"width": 390, "height": 844}
DESKTOP = {"width": 1280, "height": 900}
TIMEOUT_MS = 120_000  # signatures on a busy 2-core machine
ENROLLED_LABEL = "EL-tree-1_frame-1"
TWIN_LABEL = "EL-tree-2_frame-2"  # enrolled on two trees at once: no other test enrolls it


def find_chromium() -> str | None:
    """A Chromium to drive: BARKID_CHROMIUM, else Debian's (Playwright's own download is not used)."""
    for candidate in (os.environ.get("BARKID_CHROMIUM"), "/usr/bin/chromium", shutil.which("chromium"),
                      shutil.which("chromium-browser")):
        if candidate and Path(candidate).is_file() and os.access(candidate, os.X_OK):
            return candidate
    return None


@pytest.fixture(scope="module")
def browser():
    executable = find_chromium()
    if executable is None:
        pytest.skip("no Chromium found (apt-get install chromium, or set BARKID_CHROMIUM)")
    with playwright_sync.sync_playwright() as driver:
        chromium = driver.chromium.launch(executable_path=executable, args=["--no-sandbox"])
        yield chromium
        chromium.close()


@pytest.fixture(scope="module")
def enrolled_tree(server, keys, synth_crops) -> dict:
    """EL-tree-1 with its frame-1 surface enrolled through the API (all but the held-out photos)."""
    with server.client(keys.enroll) as client:
        tree = client.post("/v1/trees", json={"external_ref": "EL-tree-1", "species": "elm"})
        assert tree.status_code == 201, tree.text
        photos, held_out = split(synth_crops, ENROLLED_LABEL)
        files = [("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in photos]
        surface = client.post(f"/v1/trees/{tree.json()['id']}/surfaces", files=files, data={"label": ENROLLED_LABEL})
        assert surface.status_code == 201, surface.text
    return {"tree": tree.json(), "held_out": held_out}


def snap(page, name: str) -> None:
    """Save the page at a phone and a desktop size when BARKID_UI_SCREENSHOTS names a folder."""
    folder = os.environ.get("BARKID_UI_SCREENSHOTS")
    if not folder:
        return
    Path(folder).mkdir(parents=True, exist_ok=True)
    for size, viewport in (("phone", PHONE), ("desktop", DESKTOP)):
        page.set_viewport_size(viewport)
        page.wait_for_timeout(200)
        page.screenshot(path=str(Path(folder) / f"{name}-{size}.png"), full_page=True)
    page.set_viewport_size(PHONE)


def open_ui(browser, server, key: str):
    """A phone-sized page of /ui with `key` entered in the key form."""
    context = browser.new_context(viewport=PHONE, device_scale_factor=1, has_touch=True)
    context.set_default_timeout(TIMEOUT_MS)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.goto(server.url + "/ui")
    page.locator("#key-input").fill(key)
    page.locator("#key-form button").click()
    page.locator("#who-text").wait_for()
    page.errors = errors
    return page


def test_page_and_its_script_are_served_without_a_key(server):
    page = httpx.get(server.url + "/ui", timeout=30)
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert 'capture="environment"' in page.text and "/ui/static/ui.js" in page.text
    script = httpx.get(server.url + "/ui/static/ui.js", timeout=30)
    assert script.status_code == 200 and "X-API-Key" in script.text


def test_keys_me_tells_the_role_and_label_of_the_calling_key(server, keys):
    with server.client(keys.enroll) as client:
        answer = client.get("/v1/keys/me")
    assert answer.status_code == 200, answer.text
    assert answer.json()["role"] == "enroll" and set(answer.json()) == {"id", "role", "label"}
    with server.client(keys.identify) as client:
        assert client.get("/v1/keys/me").json()["role"] == "identify"
    with server.client("not-a-key") as client:
        assert_problem(client.get("/v1/keys/me"), 401, type="unauthorized")


def test_identify_page_names_the_tree_of_a_held_out_photo(browser, server, keys, enrolled_tree):
    page = open_ui(browser, server, keys.identify)
    page.locator("#identify-photo").set_input_files(str(enrolled_tree["held_out"][0]))
    page.locator("#identify-form button").click()
    verdict = page.locator("#identify-result .verdict")
    verdict.wait_for()
    assert "match" in verdict.get_attribute("class"), verdict.inner_text()
    assert "EL-tree-1" in verdict.inner_text()
    best = page.locator("#identify-result .candidate").first
    assert best.get_attribute("data-tree") == "EL-tree-1"
    assert best.locator(".bar .fill.pass").count() == 1 and best.locator(".bar .threshold").count() == 1
    # The kept query photo beside the enrolled one, matches drawn, for the best candidates.
    page.wait_for_function("(() => { const d = [...document.querySelectorAll('#identify-result figure.matches img')];"
                           " return d.length > 0 && d.every(i => i.naturalWidth > 0); })()")
    snap(page, "identify")
    assert page.errors == []


def test_identify_page_shows_novel_surface_for_a_never_enrolled_photo(browser, server, keys, enrolled_tree,
                                                                      synth_crops):
    page = open_ui(browser, server, keys.identify)
    page.locator("#identify-photo").set_input_files(str(photos_of(synth_crops, NEVER_ENROLLED[1])[0]))
    page.locator("#identify-form button").click()
    verdict = page.locator("#identify-result .verdict")
    verdict.wait_for()
    assert "novel" in verdict.get_attribute("class") and "Novel surface" in verdict.inner_text()
    snap(page, "identify-novel")
    assert page.errors == []


def test_enrolling_a_surface_shows_it_with_its_photos_on_the_tree_page(browser, server, keys, synth_crops):
    page = open_ui(browser, server, keys.enroll)
    page.goto(server.url + "/ui#enroll")
    snap(page, "enroll")
    page.locator("#tree-form [name=external_ref]").fill("EL-tree-2")
    page.locator("#tree-form [name=species]").fill("elm")
    page.locator("#tree-form button").click()
    page.wait_for_url("**#tree/*")
    playwright_sync.expect(page.locator("#tree-title")).to_have_text("EL-tree-2", timeout=TIMEOUT_MS)
    page.goto(server.url + "/ui#enroll")
    photos = photos_of(synth_crops, "EL-tree-2_frame-1")[:3]
    page.locator("#surface-form [name=tree]").fill("EL-tree-2")
    page.locator("#surface-form [name=label]").fill("EL-tree-2_frame-1")
    page.locator("#surface-form [name=photos]").set_input_files([str(p) for p in photos])
    page.locator("#surface-form button").click()
    surface = page.locator('#tree-surfaces [data-surface="EL-tree-2_frame-1"]')
    surface.wait_for()
    page.wait_for_function("() => document.querySelectorAll('#tree-surfaces img.thumb').length === 3 && "
                           "[...document.querySelectorAll('#tree-surfaces img.thumb')].every(i => i.naturalWidth > 0)")
    assert "3 photos" in surface.inner_text()
    # The strip shows 256 px thumbnails; a tap opens the photo as enrolled.
    sides = page.eval_on_selector_all("#tree-surfaces img.thumb", "ims => ims.map(i => Math.max(i.naturalWidth, i.naturalHeight))")
    assert all(0 < side <= 256 for side in sides), sides
    page.locator("#tree-surfaces img.thumb").first.click()
    page.wait_for_function("() => document.querySelector('#photo-dialog').open && document.querySelector('#photo-full').naturalWidth > 0")
    full = page.locator("#photo-full").evaluate("i => Math.max(i.naturalWidth, i.naturalHeight)")
    assert full >= max(sides)
    page.locator("#photo-dialog button").click()
    snap(page, "tree")
    page.goto(server.url + "/ui#trees")
    playwright_sync.expect(page.locator("#tree-list")).to_contain_text("EL-tree-2", timeout=TIMEOUT_MS)
    snap(page, "trees")
    assert page.errors == []


def test_bulk_job_page_follows_the_job_to_its_end_with_each_failed_photo(browser, server, keys, synth_crops,
                                                                         tmp_path):
    archive = tmp_path / "bulk.zip"
    with zipfile.ZipFile(archive, "w") as z:
        for photo in photos_of(synth_crops, "RP-tree-1_frame-1")[:2]:
            z.write(photo, f"RP-tree-1_frame-1/{photo.name}")
        z.writestr("RP-tree-1_frame-1/broken.jpg", b"these bytes are no photo")
    page = open_ui(browser, server, keys.enroll)
    page.goto(server.url + "/ui#enroll")
    page.locator("#bulk-form [name=archive]").set_input_files(str(archive))
    page.locator("#bulk-form button").click()
    page.wait_for_url("**#job/*")
    page.wait_for_function("() => document.querySelector('#job-status').dataset.status === 'done'")
    assert page.locator("#job-progress").evaluate("p => p.value") == 1
    assert "2 done · 1 failed" in page.locator("#job-counts").inner_text()
    failed = page.locator("#job-failed .failed-item")
    assert failed.count() == 1 and "broken.jpg" in failed.inner_text()
    assert len(failed.locator("span").inner_text().strip()) > 0  # the reason
    snap(page, "job")
    assert page.errors == []


def test_identify_key_cannot_see_the_enroll_page(browser, server, keys):
    page = open_ui(browser, server, keys.identify)
    assert page.locator("#nav-enroll").is_hidden()
    assert page.locator('#nav a[href="#identify"]').is_visible()
    page.goto(server.url + "/ui#enroll")
    page.locator("#enroll-refused").wait_for()
    assert page.locator("#enroll-forms").is_hidden()
    snap(page, "enroll-refused")
    assert page.errors == []


def test_a_tree_page_lists_the_identification_that_named_it_with_its_match_drawing(browser, server, keys,
                                                                                  enrolled_tree):
    page = open_ui(browser, server, keys.identify)
    page.locator("#identify-photo").set_input_files(str(enrolled_tree["held_out"][-1]))
    with page.expect_response(lambda r: r.url.endswith("/v1/identify")) as identified:
        page.locator("#identify-form button").click()
    answer = identified.value.json()
    page.locator("#identify-result .verdict a").click()
    page.wait_for_url(f"**#tree/{enrolled_tree['tree']['id']}")
    sighting = page.locator(f'#tree-sightings .sighting[data-identification="{answer["identification_id"]}"]')
    sighting.wait_for()
    assert sighting.get_attribute("data-answer") == "true" and sighting.get_attribute("data-ambiguous") == "false"
    assert "named this tree" in sighting.inner_text()
    assert float(sighting.locator(".score").inner_text()) == answer["candidates"][0]["score"]
    newest = page.locator("#tree-sightings .sighting").first.get_attribute("data-identification")
    assert int(newest) == answer["identification_id"]
    sighting.locator(".drawing-link").click()
    page.wait_for_function("() => document.querySelector('#photo-dialog').open && document.querySelector('#photo-full').naturalWidth > 0")
    snap(page, "tree-sightings")
    assert page.errors == []


def test_identify_page_shows_an_ambiguous_answer_with_both_trees(browser, server, keys, synth_crops):
    """The same photos enrolled on two trees: neither is ahead, so the answer is ambiguous."""
    photos, held_out = split(synth_crops, TWIN_LABEL)
    twins = []
    with server.client(keys.enroll) as client:
        for ref in ("TWIN-a", "TWIN-b"):
            tree = client.post("/v1/trees", json={"external_ref": ref})
            assert tree.status_code == 201, tree.text
            files = [("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in photos]
            surface = client.post(f"/v1/trees/{tree.json()['id']}/surfaces", files=files,
                                  data={"label": TWIN_LABEL, "allow_duplicate": "true"})
            assert surface.status_code == 201, surface.text
            twins.append(ref)
    page = open_ui(browser, server, keys.identify)
    page.locator("#identify-photo").set_input_files(str(held_out[0]))
    page.locator("#identify-form button").click()
    verdict = page.locator("#identify-result .verdict")
    verdict.wait_for()
    assert "ambiguous" in verdict.get_attribute("class"), verdict.inner_text()
    assert "Ambiguous" in verdict.inner_text() and "Neither is the answer" in verdict.inner_text()
    shown = page.eval_on_selector_all("#identify-result .candidate", "cs => cs.map(c => c.dataset.tree)")
    assert set(twins) <= set(shown[:2]), shown
    snap(page, "identify-ambiguous")
    assert page.errors == []


def test_identify_page_sends_a_second_photo_for_one_answer(browser, server, keys, enrolled_tree):
    page = open_ui(browser, server, keys.identify)
    first, second = enrolled_tree["held_out"][:2]
    page.locator("#identify-photo").set_input_files(str(first))
    page.locator("#identify-second summary").click()
    page.locator("#identify-photo-2").set_input_files(str(second))
    with page.expect_response(lambda r: r.url.endswith("/v1/identify")) as identified:
        page.locator("#identify-form button").click()
    answer = identified.value.json()
    assert len(answer["photos"]) == 2  # both photos went in one request
    verdict = page.locator("#identify-result .verdict")
    verdict.wait_for()
    assert "match" in verdict.get_attribute("class") and "EL-tree-1" in verdict.inner_text()
    snap(page, "identify-two-photos")
    assert page.errors == []


def test_identify_page_shows_the_advice_to_retake_a_blurred_photo(browser, server, keys, enrolled_tree, tmp_path):
    import cv2

    image = cv2.imread(str(enrolled_tree["held_out"][0]))
    blurred = tmp_path / "blurred.jpg"
    cv2.imwrite(str(blurred), cv2.GaussianBlur(image, (0, 0), 12.0))
    page = open_ui(browser, server, keys.identify)
    page.locator("#identify-photo").set_input_files(str(blurred))
    page.locator("#identify-form button").click()
    verdict = page.locator("#identify-result .verdict.retake")
    verdict.wait_for()
    assert "to identify" in verdict.inner_text()  # "too blurred" or "too little texture"
    assert "again" in page.locator("#identify-result .advice").inner_text()
    snap(page, "identify-retake")
    assert page.errors == []


def test_every_answer_carries_the_security_headers_and_the_page_a_strict_policy(server, keys):
    with server.client() as client:
        answers = {"page": client.get("/ui"), "script": client.get("/ui/static/ui.js"),
                   "refused": client.get("/v1/trees"), "health": client.get("/healthz"),
                   "docs": client.get("/docs")}
    for name, answer in answers.items():
        assert answer.headers["x-content-type-options"] == "nosniff", name
        assert answer.headers["referrer-policy"] == "no-referrer", name
        assert "frame-ancestors 'none'" in answer.headers["content-security-policy"], name
    policy = answers["page"].headers["content-security-policy"]
    assert "script-src 'self'" in policy and "default-src 'none'" in policy and "unsafe-inline" not in policy
    assert answers["refused"].status_code == 401
    assert answers["refused"].headers["content-security-policy"].startswith("default-src 'none'")


def test_the_page_works_under_its_content_security_policy_and_refuses_inline_script(browser, server, keys,
                                                                                   enrolled_tree):
    page = open_ui(browser, server, keys.identify)
    violations: list[str] = []
    page.on("console", lambda message: violations.append(message.text)
            if "Content Security Policy" in message.text else None)
    page.locator("#identify-photo").set_input_files(str(enrolled_tree["held_out"][0]))
    page.locator("#identify-form button").click()
    page.locator("#identify-result .verdict").wait_for()
    page.wait_for_function("(() => { const d = [...document.querySelectorAll('#identify-result figure.matches img')];"
                           " return d.length > 0 && d.every(i => i.naturalWidth > 0); })()")
    bar = page.locator("#identify-result .candidate .bar .fill").first
    assert bar.evaluate("node => node.style.width").endswith("%")  # set through CSSOM, allowed
    assert violations == [] and page.errors == []
    # An injected inline script does not run: the policy holds, and the browser says so.
    page.evaluate("() => { const s = document.createElement('script'); s.textContent = 'window.injected = 1';"
                  " document.body.append(s); }")
    page.wait_for_timeout(200)
    assert page.evaluate("() => window.injected") is None
    assert any("script-src" in v for v in violations), violations
