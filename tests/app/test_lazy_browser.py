"""The Ground-truth page's dataset browser reads what it shows: on a dataset of many scenes, one broken
scene does not stop the others, and previous / next cross from one scene to the next."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "data"))
from app_testing import _app, _texts, fake, sample_dataset  # noqa: E402,F401
from test_bop_lazy import make_dataset  # noqa: E402

from deep6dpose.app.roots import ROOTS_ENV  # noqa: E402


def test_the_browser_reads_only_the_shown_scene(fake, tmp_path, monkeypatch):
    root = make_dataset(tmp_path / "many", scenes=12, images=2)
    broken = root / "test" / "000009" / "scene_gt.json"
    broken.write_text("{not json")
    monkeypatch.setenv(ROOTS_ENV, str(tmp_path))
    at = _app()
    at.switch_page("pages/ground_truth.py").run()
    at.radio(key="gt_source").set_value("Local BOP folder").run()
    at.text_input(key="gt_path").input(str(root)).run()
    assert not at.exception and _texts(at.error) == [], _texts(at.error)  # scene 9 is not read for scene 0
    assert at.selectbox(key="local_scene").options == [str(s) for s in range(12)]
    assert at.button(key="local_prev").disabled
    at.button(key="local_next").click().run()
    at.button(key="local_next").click().run()  # from scene 0's last image to scene 1's first
    assert (at.selectbox(key="local_scene").value, at.selectbox(key="local_im").value) == (1, 0)
    at.button(key="local_prev").click().run()
    assert (at.selectbox(key="local_scene").value, at.selectbox(key="local_im").value) == (0, 1)
    at.selectbox(key="local_scene").set_value(9).run()
    assert not at.exception
    errors = _texts(at.error)
    assert len(errors) == 1 and str(broken) in errors[0] and "not valid JSON" in errors[0], errors
    at.selectbox(key="local_scene").set_value(11).run()
    assert not at.exception and _texts(at.error) == [] and at.button(key="local_next").disabled
