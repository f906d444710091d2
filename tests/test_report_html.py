"""The self-contained HTML report (--report DIR -> DIR/index.html)."""

from __future__ import annotations

import dataclasses
from html.parser import HTMLParser

import pytest

from artsfm.model import KinematicTree
from artsfm.pipeline import reconstruct
from artsfm.report_html import escape, write_html_report
from artsfm.simulate import simulate_paper

_VOID = {"meta", "img", "br", "hr", "link", "input"}
_CHECKED = {"html", "head", "body", "table", "thead", "tbody", "tr", "td", "th", "ul", "li",
            "figure", "figcaption", "h1", "h2", "p", "style", "title"}


class _TagChecker(HTMLParser):
    def __init__(self):
        super().__init__()
        self.stack: list[str] = []
        self.errors: list[str] = []
        self.img_src: list[str] = []

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.img_src.append(dict(attrs).get("src", ""))
        if tag not in _VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes {self.stack[-1] if self.stack else 'nothing'}")
            return
        self.stack.pop()


def _check_html(text: str) -> _TagChecker:
    checker = _TagChecker()
    checker.feed(text)
    checker.close()
    assert not checker.errors, checker.errors[:5]
    assert not [t for t in checker.stack if t in _CHECKED], checker.stack
    return checker


@pytest.fixture(scope="module")
def scene_and_result():
    scene = simulate_paper(0, structure_noise_px=0, motion_noise_px=0)
    result = reconstruct(scene.observations, scene.camera, scene.tree, method="paper")
    assert result.ok
    return scene, result


def test_page_is_self_contained_and_complete(scene_and_result, tmp_path):
    scene, result = scene_and_result
    path = write_html_report(result, scene.observations, scene.camera, tmp_path / "report")
    assert path == tmp_path / "report" / "index.html"
    text = path.read_text(encoding="utf-8")
    for name in ("structure.png", "angles.png", "residuals.png"):
        assert (tmp_path / "report" / name).is_file()
    assert "paper" in text
    for name in result.tree.names:
        assert name in text
    assert text.count('<img src="data:image/png;base64,') == 3
    assert 'class="rmse-per-link"' in text and 'class="rmse-per-frame"' in text
    assert "RMSE (px)" in text
    assert "error" not in text.split('class="joints"')[1].split("</table>")[0]
    # nothing external
    assert "<script" not in text and "http://" not in text and "https://" not in text
    checker = _check_html(text)
    assert all(src.startswith("data:image/png;base64,") for src in checker.img_src)
    # no temporary files of the atomic write are left behind
    assert not list((tmp_path / "report").glob(".*tmp"))


def test_truth_adds_error_columns(scene_and_result, tmp_path):
    scene, result = scene_and_result
    text = write_html_report(result, scene.observations, scene.camera, tmp_path,
                             truth=scene.truth).read_text(encoding="utf-8")
    joints = text.split('class="joints"')[1].split("</table>")[0]
    for column in ("axis error (deg)", "point error", "angle error (deg)", "truth axis"):
        assert column in joints
    _check_html(text)


def test_link_names_are_escaped(scene_and_result, tmp_path):
    scene, result = scene_and_result
    names = tuple(f"<b>{n}&</b>" for n in result.tree.names)
    renamed = dataclasses.replace(result, tree=KinematicTree(names=names, parents=result.tree.parents),
                                  diagnostics=dict(result.diagnostics, outlier_tracks=["<script>x"]))
    text = write_html_report(renamed, scene.observations, scene.camera, tmp_path).read_text(encoding="utf-8")
    assert "<b>" not in text and "<script" not in text
    assert escape(names[1]) in text
    assert "&lt;script&gt;x" in text
    _check_html(text)


def test_caveats_get_a_section_of_their_own(scene_and_result, tmp_path):
    scene, result = scene_and_result
    assert 'class="caveats"' not in write_html_report(result, scene.observations, scene.camera,
                                                      tmp_path / "a").read_text(encoding="utf-8")
    moved = dataclasses.replace(result, diagnostics=dict(
        result.diagnostics, relabelled_tracks=[{"track": "<7>", "from": "upper", "to": "fore"}]))
    text = write_html_report(moved, scene.observations, scene.camera, tmp_path / "b").read_text(encoding="utf-8")
    section = text.split("<h2>Caveats</h2>")[1].split("<h2>")[0]
    assert 'class="caveats"' in section and "&lt;7&gt; (upper -&gt; fore)" in section
    _check_html(text)


def test_escape_helper():
    assert escape('<a href="x">&\'') == "&lt;a href=&quot;x&quot;&gt;&amp;&#x27;"
