"""Untrusted strings on every page are text, never Markdown or HTML: a Markdown image, an HTML tag and a bare
URL planted in each route (a dataset's object names, a checkpoint's class and recipe names, uploaded file names,
typed and real folder paths) render to no ``<img>``, no link and no tag on the page.

What counts as rendered: every string field of every element and block the page emitted that Streamlit's front
end reads as Markdown (bodies of Markdown, headings, alerts, captions; widget labels and help; image captions;
progress texts; expander and tab labels; radio options), rendered by CommonMark with HTML on, and GFM's bare-URL
autolinks looked for in the source.
"""

from __future__ import annotations

import re
import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from app_testing import _app, _rgb_png, fake, plant_checkpoint, plant_object_name, sample_dataset  # noqa: E402,F401

from deep6dpose.app import sidebar, viewer_panel  # noqa: E402

MARKER = "evilhost"  # no Markdown character in it, so escaped text still holds it
PLANTED = f"![x](http://{MARKER}/t.png)<img src=http://{MARKER}/h.png> www.{MARKER}"
PLANTED_DIR = f"![x]({MARKER}.png)<img src={MARKER}.png>"  # a folder's own name holds no '/'

_PLAIN_TYPES = {"Text", "Json", "Code", "Arrow", "Selectbox", "MultiSelect", "TextInput", "TextArea",
                "NumberInput", "Exception", "IFrame"}
_MARKDOWN_FIELDS = {"body", "label", "help", "caption", "text", "captions"}


def _strings(at):
    """(message type, field, value) of every string field in the page's tree (main area and sidebar)."""
    def walk(msg):
        kind = type(msg).DESCRIPTOR.name
        for field, value in msg.ListFields():
            for v in (value if field.is_repeated else [value]):
                if field.type == field.TYPE_MESSAGE:
                    yield from walk(v)
                elif field.type == field.TYPE_STRING:
                    yield kind, field.name, v

    def nodes(node):
        yield node
        for child in (getattr(node, "children", None) or {}).values():
            yield from nodes(child)

    for node in nodes(at._tree):
        proto = getattr(node, "proto", None)
        if proto is not None and hasattr(proto, "ListFields"):
            yield from walk(proto)


def _is_markdown(kind: str, field: str) -> bool:
    if kind in _PLAIN_TYPES:
        return field in {"label", "help"}  # a widget's label and help are Markdown, its options and value not
    return field in _MARKDOWN_FIELDS or (kind in {"Radio", "ButtonGroup"} and field == "options")


def _seen(at, marker: str = MARKER) -> list[str]:
    """The Markdown strings that hold ``marker`` (the route was taken)."""
    return [s for kind, field, s in _strings(at) if marker in s and _is_markdown(kind, field)]


def _markup(at, marker: str = MARKER) -> list[tuple[str, str, str]]:
    """The Markdown strings holding ``marker`` that render to an image, a link or an HTML tag with it."""
    from markdown_it import MarkdownIt

    md = MarkdownIt("commonmark", {"html": True}).enable(["table", "strikethrough"])
    bad = []
    for kind, field, s in _strings(at):
        if marker not in s or not _is_markdown(kind, field):
            continue
        html = md.render(s)
        tags = [m.group(0) for m in re.finditer(r"<(?:img|a|script|iframe|svg|div|span|b)\b[^>]*>", html)]
        autolink = re.search(r"(?:https?://|www\.)[^\s]*" + re.escape(marker), s)  # GFM's bare-URL links
        if any(marker in t for t in tags) or autolink:
            bad.append((kind, field, s))
    return bad


def _assert_text(at, marker: str = MARKER, min_seen: int = 1) -> None:
    assert not at.exception, at.exception
    seen = _seen(at, marker)
    assert len(seen) >= min_seen, seen  # the routes were taken
    assert _markup(at, marker) == [], _markup(at, marker)


def test_the_check_sees_markup():
    """The check itself: a planted string left as Markdown is caught, and escaped it is not."""
    from deep6dpose.app.text import md_escape, neutralize

    class _Fake:  # an AppTest-like tree of one Markdown element
        def __init__(self, body):
            from streamlit.proto.Markdown_pb2 import Markdown

            self._tree = type("N", (), {"proto": Markdown(body=body), "children": {}})()
            self.exception = []

    assert _markup(_Fake(f"a {PLANTED}")) and _markup(_Fake(PLANTED_DIR))
    assert _markup(_Fake(f"see http://{MARKER}/x")) and _markup(_Fake(f"[l](https://{MARKER})"))
    for safe in (neutralize(PLANTED), md_escape(PLANTED), neutralize(PLANTED_DIR), neutralize(f"[l](https://{MARKER})")):
        assert _seen(_Fake(safe)) and _markup(_Fake(safe)) == [], safe


def _camera_json(tmp_path) -> bytes:
    from app_testing import H, K, W

    from deep6dpose.data import bop

    bop.save_camera(tmp_path / "camera.json", K, W, H)
    return (tmp_path / "camera.json").read_bytes()


def test_uploaded_file_names_are_text(fake, tmp_path):
    at = _app()
    at.radio(key="k_mode").set_value("camera file").run()
    at.file_uploader(key="k_file").upload(f"{PLANTED}.json", _camera_json(tmp_path), "application/json")
    data = _rgb_png(seed=3)
    at.file_uploader(key="images").upload(f"{PLANTED}.png", data, "image/png")
    at.file_uploader(key="images").upload(f"{PLANTED} again.png", data, "image/png")  # a repeat: its caption
    at.file_uploader(key="images").upload(f"{PLANTED} broken.png", b"no image", "image/png")
    at.run()
    # the subheader, the caption of the overlay and of the repeat, the K note, the error of the broken one
    _assert_text(at, min_seen=5)


def test_the_viewer_title_is_text(fake, monkeypatch):
    from deep6dpose.app import viewers

    class _Viewer:
        url = "http://127.0.0.1:1/"

    class _Registry:
        def show(self, *a, **k):
            return _Viewer()

    monkeypatch.setattr(viewers, "registry", lambda: _Registry())
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "1")
    at = _app()
    at.file_uploader(key="images").upload(f"{PLANTED}.png", _rgb_png(seed=4), "image/png")
    at.run()
    assert any("3D view" in s for s in _seen(at))
    _assert_text(at)


def test_uploaded_checkpoint_names_are_text(fake, monkeypatch):
    from deep6dpose.errors import CheckpointError

    at = _app()
    at.selectbox(key="ckpt_choice").set_value(sidebar._UPLOADED).run()
    at.file_uploader(key="ckpt_upload").upload(f"{PLANTED}.safetensors", b"fake weights", "application/octet-stream")
    at.run()
    _assert_text(at)  # the threshold's caption names the checkpoint
    at.switch_page("pages/model.py").run()  # its metadata cannot be read: the error names it
    _assert_text(at)

    def refuse(path, mtime, *a):
        raise CheckpointError(f"{path}: not a deep6dpose checkpoint")

    monkeypatch.setattr(sidebar, "load_predictor", refuse)
    at = _app()
    at.selectbox(key="ckpt_choice").set_value(sidebar._UPLOADED).run()
    at.file_uploader(key="ckpt_upload").upload(f"{PLANTED} 2.safetensors", b"other bytes", "application/octet-stream")
    at.run()
    _assert_text(at)  # the refusal names it


def test_checkpoint_class_names_are_text(fake):
    fake.classes = [(1, PLANTED), (2, "block")]  # the bundled sample's ground truth says cube
    at = _app()
    at.multiselect(key="sample_images").select("test/000000/000000.png").run()
    _assert_text(at)  # Predict's warning about the sample's objects
    at.switch_page("pages/ground_truth.py").run()
    _assert_text(at)  # Ground truth's mismatch warning


def test_checkpoint_summary_and_config_are_text(fake, monkeypatch, tmp_path):
    folder = plant_checkpoint(tmp_path / "planted_ckpts", f"x` {PLANTED} `y", note=PLANTED)
    monkeypatch.setenv(sidebar.CHECKPOINTS_ENV, str(folder))
    at = _app()
    at.switch_page("pages/model.py").run()
    assert any("Recipe" in s for s in _seen(at))
    _assert_text(at)


def test_dataset_object_names_are_text(fake, sample_dataset, tmp_path, monkeypatch):
    from deep6dpose.app.roots import ROOTS_ENV

    monkeypatch.setenv(ROOTS_ENV, str(tmp_path))
    plant_object_name(sample_dataset, PLANTED)
    at = _app()
    at.switch_page("pages/ground_truth.py").run()
    _assert_text(at)  # the mismatch warning
    at.switch_page("pages/evaluate.py").run()
    at.text_input(key="eval_path").input(str(sample_dataset)).run()
    at.button(key="eval_run").click().run()
    _assert_text(at)  # the dataset's warning, shown as the run starts
    if "_eval_job" in at.session_state:
        assert at.session_state["_eval_job"].wait(120)
        at.run()
    assert not at.exception and _markup(at) == []  # the result: names in its tables and chart
    models_key = next(k for k in at.session_state if str(k).startswith("models_dir_"))
    at.text_input(key=models_key).input(str(sample_dataset / "models")).run()
    _assert_text(at)  # the sidebar's object-models notes on the typed folder


def test_folder_paths_are_text(fake, sample_dataset, tmp_path, monkeypatch):
    from deep6dpose.app.roots import ROOTS_ENV

    monkeypatch.setenv(ROOTS_ENV, str(tmp_path))
    planted = tmp_path / PLANTED_DIR
    shutil.copytree(sample_dataset, planted)
    at = _app()
    at.switch_page("pages/ground_truth.py").run()
    at.radio(key="gt_source").set_value("Local BOP folder").run()
    for typed in (f"/nowhere/{PLANTED}", str(tmp_path / "missing" / PLANTED_DIR)):  # outside the roots; missing
        at.text_input(key="gt_path").input(typed).run()
        _assert_text(at)
    at.text_input(key="gt_path").input(str(planted / "test")).run()
    assert not at.exception, at.exception
    assert _markup(at) == []
    empty = tmp_path / "empty" / PLANTED_DIR
    (empty / "000000" / "rgb").mkdir(parents=True)
    (empty / "000000" / "scene_gt.json").write_text("{}")
    (empty / "000000" / "scene_camera.json").write_text("{}")
    at.text_input(key="gt_path").input(str(empty)).run()
    assert not at.exception, at.exception
    assert _markup(at) == []
    at.switch_page("pages/evaluate.py").run()
    at.text_input(key="eval_path").input(str(planted)).run()
    at.button(key="eval_run").click().run()
    if "_eval_job" in at.session_state:
        assert at.session_state["_eval_job"].wait(120)
        at.run()
    _assert_text(at)  # the result's heading names the folder
    models_key = next(k for k in at.session_state if str(k).startswith("models_dir_"))
    at.text_input(key=models_key).input(f"/nowhere/{PLANTED}").run()
    _assert_text(at)  # the sidebar's refusal of a typed models folder
    at.text_input(key=models_key).input(str(planted / "nothing here")).run()
    _assert_text(at, marker=MARKER)  # the sidebar's note on a folder without models
