"""The page as the teacher's and operator's tool (issue 12), in headless chromium against a real
`den3d serve` with the ``manual`` promotion policy (so every taught version is a candidate).

Through the page only: teach a category from three uploaded COIL-20 images, promote the
candidate after its per-category comparison, review a recognition with its views and correct it
in one click, discard the candidate that correction made and undo the correction, rename and
delete a category, list a category's examples. Every outcome is checked through the API, not
just on the page. Same browser rules as tests/service/test_ui.py (Debian's chromium, never a
downloaded one).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import pytest

from service.cli.client import Den3dClient
from tests.conftest import coil20_triplet
from tests.support.browser import watch
from tests.support.server import ADMIN_KEY, READ_KEY, TEACH_KEY, Server

T = TypeVar("T")


def until(probe: Callable[[], T | None], what: str, timeout_s: float = 90.0) -> T:
    """Poll ``probe`` until it returns something truthy (a learning job ends in seconds)."""
    deadline = time.monotonic() + timeout_s
    while True:
        found = probe()
        if found:
            return found
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.25)


@pytest.fixture
def manual_server(
    tmp_path: Path, coil20: Path, monkeypatch: pytest.MonkeyPatch
) -> Iterator[Server]:
    """duck and block taught (v1, the first version, promoted); new versions wait for an admin."""
    monkeypatch.setenv("DEN3D_PROMOTION_POLICY", "manual")
    srv = Server(tmp_path / "den3d.db", tmp_path / "server.log")
    srv.start()
    try:
        with Den3dClient(srv.url, TEACH_KEY, wait_timeout_s=180) as teacher:
            for label, obj in (("duck", 1), ("block", 2)):
                # 10 examples: every 5th is held out, so both have held-out rows to compare on
                examples = [coil20_triplet(coil20, obj, s) for s in range(0, 20, 2)]
                done = teacher.teach(label, examples=examples, wait=True)
                assert done.job is not None and done.job.status == "succeeded", done
        yield srv
    finally:
        srv.stop()


def _teach_car_from_three_uploaded_images(page: Any, api: Den3dClient, coil20: Path) -> Any:
    """Teach a category from three uploaded images (and wait for its job)."""
    from playwright.sync_api import expect

    page.fill("#teach-label", "car")
    for i, view in enumerate((0, 24, 48)):
        page.set_input_files(f"#teach-view-{i}", str(coil20 / f"obj3__{view}.png"))
    expect(page.locator("#teach-preview-2")).to_be_visible()
    page.check("#teach-wait")
    page.click("#teach-submit")
    expect(page.locator("#status")).to_contain_text(
        'Stored 1 example of "car"; job', timeout=120_000
    )
    expect(page.locator("#status")).to_contain_text("succeeded: model v2")
    assert {c.name: c.example_count for c in api.categories()}["car"] == 1
    v2 = api.model(2)
    assert v2.decision == "candidate" and not v2.active and "car" in v2.categories
    assert page.input_value("#teach-label") == ""  # the form is reset for the next object
    return v2


def _compare_the_candidate_and_promote_it(page: Any, api: Den3dClient, v2: Any) -> None:
    """The candidate, compared per category with the active version, then promoted."""
    from playwright.sync_api import expect

    card = page.locator('#candidates [data-candidate="2"]')
    expect(card).to_be_visible(timeout=20_000)
    expect(card).to_contain_text("manual promotion policy")
    evaluation = v2.evaluation
    assert evaluation is not None and evaluation.active is not None
    for name, score in evaluation.candidate.per_category.items():
        cells = card.locator(f'tr[data-category="{name}"] td').all_inner_texts()
        before = evaluation.active.per_category[name]
        assert cells[1] == f"{100 * before.accuracy:.1f} % ({before.n})"
        assert cells[2] == f"{100 * score.accuracy:.1f} % ({score.n})"
    assert set(evaluation.candidate.per_category) >= {"duck", "block"}
    assert "car" in evaluation.categories_without_held_out  # one example: nothing held out
    expect(card).to_contain_text("too few examples to hold any out (not gated): car")
    expect(page.locator('#versions tr[data-version="2"] td').nth(6)).to_have_text("candidate")
    page.click('button[data-promote="2"]')
    expect(page.locator("#status")).to_have_text("v2 is now the active version")
    assert api.models().active_version == 2 and api.model(2).decision == "promoted"
    expect(page.locator("#active-version")).to_have_text("v2")
    expect(page.locator("#candidates")).to_contain_text("no candidate or held version")


def _review_a_recognition_and_correct_it(
    page: Any, api: Den3dClient, url: str, coil20: Path
) -> tuple[str, Any]:
    """A recognition with its views, corrected in one click."""
    from playwright.sync_api import expect

    with Den3dClient(url, READ_KEY) as robot:
        seen = robot.recognize(coil20_triplet(coil20, 4, 5))  # a cat: never taught
    assert seen.recognition_id is not None
    rid = seen.recognition_id
    row = page.locator(f'#recognitions tr[data-recognition="{rid}"]')
    until(lambda: any(r.id == rid for r in api.recognitions()), "the kept recognition")
    page.click("#refresh")
    expect(row).to_be_visible()
    expect(row.locator("img.thumb[data-loaded=true]")).to_have_count(1)
    size = row.locator("img.thumb").evaluate("img => [img.naturalWidth, img.naturalHeight]")
    assert size == [3 * 128, 128]  # the montage of the three views the service used
    cells = row.locator("td").all_inner_texts()
    assert cells[1] == seen.label and cells[2] == f"{100 * seen.confidence:.1f} %"
    assert cells[3] == ("yes" if seen.known else "no: unknown")
    assert cells[4] == f"v{seen.model_version}"
    row.locator(f'input[data-draft="correct:{rid}"]').fill("cat")
    row.locator(f'button[data-correct="{rid}"]').click()
    expect(page.locator("#status")).to_contain_text('Stored 1 example of "cat" from recognition')
    expect(row).to_contain_text('corrected to "cat"')
    listed = api.category_examples("cat")
    assert listed.total == 1 and listed.examples[0].recognition_id == rid
    assert listed.examples[0].source == "correct"
    return rid, listed


def _discard_the_candidate_the_correction_made(page: Any, api: Den3dClient) -> None:
    """The candidate that correction made: discarded."""
    from playwright.sync_api import expect

    v3 = until(
        lambda: next((v for v in api.models().versions if "cat" in v.categories), None),
        "the version learned from the correction",
    )
    assert v3.decision == "candidate"
    page.click("#refresh")
    expect(page.locator(f'#candidates [data-candidate="{v3.version}"]')).to_be_visible()
    shot = os.environ.get("DEN3D_UI_TEACHER_SCREENSHOT")
    if shot:  # e.g. docs/ui-teacher.png
        page.screenshot(path=shot, full_page=True)
    page.click(f'button[data-discard="{v3.version}"]')
    expect(page.locator("#status")).to_have_text(f"v{v3.version} is discarded")
    assert api.model(v3.version).decision == "discarded"
    assert api.models().active_version == 2
    row = page.locator(f'#versions tr[data-version="{v3.version}"] td')
    expect(row.nth(6)).to_have_text("discarded")


def _undo_the_correction(page: Any, api: Den3dClient, rid: str, listed: Any) -> None:
    """The correction itself undone (an admin change: a new version, not gated)."""
    from playwright.sync_api import expect

    page.click(f'button[data-undo-correct="{rid}"]')
    expect(page.locator("#status")).to_contain_text('forget 1 example of "cat"')
    undo = [c for c in api.changes() if c.category == "cat"]
    forgot = next(c for c in undo if c.kind == "forget_examples")
    assert forgot.example_ids == [listed.examples[0].id]
    # its only example gone, the category goes too (recorded as a change of its own)
    assert {c.kind for c in undo} <= {"forget_examples", "forget_category"}
    # Applied before the next change is asked for: a rename that lands while the worker is
    # still applying this one loses the category (the xfail in tests/service/test_client.py).
    until(
        lambda: all(c.applied_version for c in api.changes()), "the undo applied by a new version"
    )


def _rename_a_category(page: Any, api: Den3dClient) -> None:
    """Rename a category (then its name, with a space and a slash, travels percent-encoded)."""
    from playwright.sync_api import expect

    page.fill('input[data-draft="rename:block"]', "wooden block/large")
    page.click('button[data-rename="block"]')
    expect(page.locator("#status")).to_contain_text('rename "block" → "wooden block/large"')
    renamed = until(
        lambda: next((c for c in api.changes() if c.kind == "rename" and c.applied_version), None),
        "the rename applied by a new version",
    )
    assert renamed.category == "block" and renamed.target == "wooden block/large"
    active = api.model(renamed.applied_version or 0)
    assert "wooden block/large" in active.categories and "block" not in active.categories
    until(lambda: api.models().active_version == active.version, "the renamed version active")
    expect(page.locator('#categories tr[data-category="wooden block/large"]')).to_be_visible()
    expect(page.locator('#categories tr[data-category="block"]')).to_have_count(0)


def _merge_one_object_taught_under_two_names(
    page: Any, api: Den3dClient, url: str, coil20: Path
) -> None:
    """Merge: one object taught under two names."""
    from playwright.sync_api import expect

    with Den3dClient(url, TEACH_KEY, wait_timeout_s=180) as teacher:
        examples = [coil20_triplet(coil20, 1, s) for s in range(1, 8, 2)]
        done = teacher.teach("duckie", examples=examples, wait=True)
    assert done.job is not None and done.job.result_version is not None
    api.activate(done.job.result_version)  # a candidate (manual policy): promoted by the API
    page.click("#refresh")
    page.select_option('select[data-draft="merge:duckie"]', "duck")
    page.click('button[data-merge="duckie"]')
    expect(page.locator("#status")).to_contain_text('merge "duckie" into "duck" (4 examples)')
    merged = until(
        lambda: next((c for c in api.changes() if c.kind == "merge" and c.applied_version), None),
        "the merge applied by a new version",
    )
    until(lambda: api.models().active_version == merged.applied_version, "the merge active")
    assert "duckie" not in api.model(merged.applied_version or 0).categories
    assert {c.name: c.example_count for c in api.categories()}["duck"] == 14
    page.click("#refresh")
    expect(page.locator('#categories tr[data-category="duckie"]')).to_have_count(0)
    expect(page.locator('#categories tr[data-category="duck"] td').nth(1)).to_have_text("14")


def _list_a_categorys_examples(page: Any, api: Den3dClient) -> None:
    """A category's stored examples, with their views."""
    from playwright.sync_api import expect

    page.click('button[data-examples="wooden block/large"]')
    examples = api.category_examples("wooden block/large", limit=100)
    expect(page.locator("#examples tbody tr")).to_have_count(len(examples.examples))
    expect(page.locator("#examples-total")).to_have_text(f"{examples.total} stored examples")
    held = sum(e.held_out for e in examples.examples)
    assert held >= 2 and page.locator("#examples td", has_text="held out").count() == held
    expect(page.locator("#examples img.thumb[data-loaded=true]").first).to_be_visible()
    page.click("#examples-close")


def _delete_a_category_in_two_clicks(page: Any, api: Den3dClient) -> None:
    """Delete a category: the first click only arms the button."""
    from playwright.sync_api import expect

    delete = page.locator('button[data-delete="car"]')
    delete.click()
    expect(delete).to_have_text("Click again to delete")
    assert not any(c.kind == "forget_category" and c.category == "car" for c in api.changes())
    delete.click()
    expect(page.locator("#status")).to_contain_text("Change #")
    expect(page.locator("#status")).to_contain_text('forget "car"')
    gone = until(
        lambda: next(
            (
                c
                for c in api.changes()
                if c.kind == "forget_category" and c.category == "car" and c.applied_version
            ),
            None,
        ),
        "the forget applied by a new version",
    )
    until(lambda: api.models().active_version == gone.applied_version, "the forget active")
    assert "car" not in api.model(gone.applied_version or 0).categories
    page.click("#refresh")
    expect(page.locator('#categories tr[data-category="car"]')).to_have_count(0)
    shown = page.locator('#changes tr[data-kind="forget_category"]', has_text='forget "car"')
    expect(shown).to_have_count(1)


def test_teach_review_correct_promote_discard_rename_delete_in_the_page(
    chromium: Any, manual_server: Server, coil20: Path
) -> None:
    from playwright.sync_api import expect

    api = Den3dClient(manual_server.url, ADMIN_KEY, wait_timeout_s=180)
    assert api.models().active_version == 1

    page = chromium.new_page(viewport={"width": 1400, "height": 1000})
    problems = watch(page)
    page.set_default_timeout(30_000)
    page.goto(f"{manual_server.url}/ui")
    page.fill("#key", ADMIN_KEY)
    page.click("#save-key")
    page.wait_for_selector("body[data-loaded=true]")
    expect(page.locator("#candidates")).to_contain_text("no candidate or held version")

    # One scenario on one page, stage by stage: each stage starts where the one before left off.
    v2 = _teach_car_from_three_uploaded_images(page, api, coil20)
    _compare_the_candidate_and_promote_it(page, api, v2)
    rid, listed = _review_a_recognition_and_correct_it(page, api, manual_server.url, coil20)
    _discard_the_candidate_the_correction_made(page, api)
    _undo_the_correction(page, api, rid, listed)
    _rename_a_category(page, api)
    _merge_one_object_taught_under_two_names(page, api, manual_server.url, coil20)
    _list_a_categorys_examples(page, api)
    _delete_a_category_in_two_clicks(page, api)

    # The key never reaches the page's text or markup; a refused change shows the reason.
    assert ADMIN_KEY not in page.content() and ADMIN_KEY not in page.inner_text("body")
    page.fill("#key", READ_KEY)
    page.click("#save-key")
    page.wait_for_selector("body[data-loaded=true]")
    page.click('button[data-delete="duck"]')
    page.click('button[data-delete="duck"]')
    expect(page.locator("#status")).to_contain_text("needs the 'admin' role")
    assert "duck" in [c.name for c in api.categories()]
    assert not problems, problems
    page.close()
    api.close()


def test_the_page_says_what_is_missing_before_sending_anything(
    chromium: Any, manual_server: Server
) -> None:
    from playwright.sync_api import expect

    page = chromium.new_page()
    problems = watch(page)
    sent: list[str] = []
    page.on("request", lambda r: sent.append(f"{r.method} {r.url}") if r.method != "GET" else None)
    page.goto(f"{manual_server.url}/ui")
    page.fill("#key", TEACH_KEY)
    page.click("#save-key")
    page.wait_for_selector("body[data-loaded=true]")
    page.click("#teach-submit")
    expect(page.locator("#status.error")).to_have_text("Teaching: type the label first")
    page.fill("#teach-label", "mug")
    page.click("#teach-submit")
    expect(page.locator("#status.error")).to_contain_text("choose an image for view 0, view 1")
    page.click('button[data-rename="duck"]')
    expect(page.locator("#status.error")).to_contain_text("type the new name first")
    page.click('button[data-merge="duck"]')
    expect(page.locator("#status.error")).to_contain_text("choose the category to merge it into")
    assert sent == []
    # A teach key may not rename: the server's reason is shown.
    page.fill('input[data-draft="rename:duck"]', "rubber duck")
    page.click('button[data-rename="duck"]')
    expect(page.locator("#status.error")).to_contain_text("needs the 'admin' role")
    # An admin renaming onto a taught name: the server's 409 detail, verbatim.
    page.fill("#key", ADMIN_KEY)
    page.click("#save-key")
    page.wait_for_selector("body[data-loaded=true]")
    page.fill('input[data-draft="rename:duck"]', "block")
    page.click('button[data-rename="duck"]')
    expect(page.locator("#status.error")).to_contain_text('Renaming "duck" failed (409): ')
    with Den3dClient(manual_server.url, READ_KEY) as api:
        assert sorted(c.name for c in api.categories()) == ["block", "duck"]
        assert api.changes() == []
    assert not problems, problems
    page.close()
