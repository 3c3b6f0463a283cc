"""Bad checkpoints and malicious pickles through the library, the CLIs and the sidebar upload; torch.load only with weights_only=True.

Moved from tests/test_bad_inputs.py; the shared corpus tables and helpers are in ``bad_common.py``."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bad_common import (  # noqa: F401 - names and fixtures shared by the bad-input tests
    BAD, BAD_CHECKPOINTS, CheckpointError, PY, REPO, _app, _as_upload, _errors, _one_error_line, _png,
    _python_sources, _upload, ast, good_checkpoint, load_checkpoint, mbi, os, pytest, re, shutil, subprocess,
)


@pytest.mark.parametrize("name", sorted(BAD_CHECKPOINTS))
def test_bad_checkpoints_are_refused(name, tmp_path, monkeypatch):
    from deep6dpose.inference.predictor import Predictor

    monkeypatch.chdir(tmp_path)  # where the malicious pickles would create their marker
    path = BAD / "checkpoints" / name
    for load in (load_checkpoint, Predictor.from_checkpoint):
        with pytest.raises(CheckpointError, match=re.escape(BAD_CHECKPOINTS[name])) as e:
            load(path)
        assert str(path) in str(e.value)
    assert not (tmp_path / mbi.PICKLE_MARKER).exists()


@pytest.mark.parametrize("name", ["malicious_pickle.pt", "malicious_pickle.pkl"])
def test_malicious_pickles_are_live_but_never_run(name, tmp_path):
    """The payload is real: ``torch.load(weights_only=False)`` creates the marker; the safe paths do not."""
    path = BAD / "checkpoints" / name
    safe, unsafe = tmp_path / "safe", tmp_path / "unsafe"
    safe.mkdir(), unsafe.mkdir()
    code = ("import sys, torch\n"
            "try:\n    torch.load(sys.argv[1], weights_only=True)\nexcept Exception as e:\n    print('refused', e)\n")
    r = subprocess.run([PY, "-c", code, str(path)], cwd=safe, capture_output=True, text=True, timeout=120)
    assert "refused" in r.stdout and not (safe / mbi.PICKLE_MARKER).exists()
    loader = "torch.load(sys.argv[1], weights_only=False)" if name.endswith(".pt") else \
        "pickle.loads(open(sys.argv[1], 'rb').read())"
    subprocess.run([PY, "-c", f"import sys, pickle, torch\n{loader}\n", str(path)], cwd=unsafe,
                   capture_output=True, timeout=120)
    assert (unsafe / mbi.PICKLE_MARKER).exists()
    r = subprocess.run([PY, "-m", "deep6dpose.cli.evaluate", "--checkpoint", str(path), "--data", str(REPO / "assets" / "samples")],
                       cwd=safe, capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 2 and not (safe / mbi.PICKLE_MARKER).exists()


@pytest.mark.parametrize("name", sorted(BAD_CHECKPOINTS))
def test_evaluate_cli_refuses_bad_checkpoints(name, tiny_bop, tmp_path, capsys, monkeypatch):
    from deep6dpose.cli.evaluate import main

    monkeypatch.chdir(tmp_path)
    path = BAD / "checkpoints" / name
    assert main(["--checkpoint", str(path), "--data", str(tiny_bop.root), "--out", str(tmp_path / "ev"),
                 "--no-progress"]) == 2
    _one_error_line(capsys.readouterr().err, str(path), BAD_CHECKPOINTS[name])
    assert not (tmp_path / "ev").exists() and not (tmp_path / mbi.PICKLE_MARKER).exists()


def test_cli_processes_exit_2_with_one_line(tmp_path, tiny_bop):
    """The real processes (python -m ...): status 2, one stderr line, no traceback."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    broken = tmp_path / "broken"
    shutil.copytree(tiny_bop.root, broken)
    shutil.copyfile(BAD / "gt" / "not_rotation.json", broken / "train" / "000000" / "scene_gt.json")
    cases = [
        (["deep6dpose.cli.synth", "--models", "/nonexistent", "--out", str(tmp_path / "s"), "--num-images", "2"],
         "/nonexistent"),
        (["deep6dpose.cli.synth", "--models", str(BAD / "gt"), "--out", str(tmp_path / "s"), "--num-images", "2"],
         "no BOP models"),
        (["deep6dpose.cli.evaluate", "--checkpoint", str(BAD / "checkpoints/truncated.safetensors"), "--data",
          str(tiny_bop.root)], "truncated"),
        (["deep6dpose.cli.evaluate", "--checkpoint", str(BAD / "checkpoints/random_bytes.safetensors"), "--data",
          str(broken)], "not a rotation matrix"),  # the dataset is read first
        (["deep6dpose.cli.evaluate", "--checkpoint", "/nonexistent.safetensors", "--data", str(tiny_bop.root)],
         "file not found"),
    ]
    for args, text in cases:
        r = subprocess.run([PY, "-m", *args], cwd=tmp_path, capture_output=True, text=True, timeout=180, env=env)
        assert r.returncode == 2, (args, r.stderr)
        _one_error_line(r.stderr, text)


@pytest.mark.parametrize("name", sorted(BAD_CHECKPOINTS))
def test_uploaded_bad_checkpoint_message(name, monkeypatch, tmp_path):
    from deep6dpose.app import sidebar, viewer_panel

    monkeypatch.setenv(sidebar.CHECKPOINTS_ENV, str(tmp_path / "none"))  # no bundled checkpoint
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "0")
    monkeypatch.chdir(tmp_path)
    at = _app()
    _upload(at, "ckpt_upload", _as_upload(name), (BAD / "checkpoints" / name).read_bytes(), "application/octet-stream")
    errors = [str(e.value) for e in at.sidebar.error]
    assert len(errors) == 1 and errors[0].startswith(_as_upload(name)) and BAD_CHECKPOINTS[name] in errors[0], errors
    assert "Traceback" not in errors[0]
    assert any("Choose or upload a checkpoint" in str(i.value) for i in at.info)
    assert not (tmp_path / mbi.PICKLE_MARKER).exists() and not (REPO / mbi.PICKLE_MARKER).exists()


def test_bad_checkpoints_then_a_good_one_predicts(monkeypatch, tmp_path, good_checkpoint):
    """One session: every bad checkpoint in turn (a message each), then a real one predicts a good image."""
    import torch

    from deep6dpose.app import sidebar, viewer_panel

    torch.set_num_threads(1)
    monkeypatch.setenv(sidebar.CHECKPOINTS_ENV, str(tmp_path / "none"))
    monkeypatch.setenv(viewer_panel.VIEWER_ENV, "0")
    monkeypatch.chdir(tmp_path)
    at = _app()
    for name in sorted(BAD_CHECKPOINTS):
        _upload(at, "ckpt_upload", _as_upload(name), (BAD / "checkpoints" / name).read_bytes(), "application/octet-stream")
        assert [str(e.value).startswith(_as_upload(name)) for e in at.sidebar.error] == [True]
    _upload(at, "ckpt_upload", "good.safetensors", good_checkpoint.read_bytes(), "application/octet-stream")
    assert not at.sidebar.error
    _upload(at, "images", "photo.png", _png(240, 320))
    assert not at.error, _errors(at)
    assert any(" ms " in str(m.value) and "detection" in str(m.value) for m in at.markdown)
    assert not (tmp_path / mbi.PICKLE_MARKER).exists()


def test_no_torch_load_without_weights_only_true():
    offenders, seen = [], 0
    for path in _python_sources():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            f = node.func
            name = (f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else "")
            owner = f.value.id if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) else ""
            if name == "load" and owner == "torch":
                seen += 1
                kw = {k.arg: k.value for k in node.keywords}
                ok = isinstance(kw.get("weights_only"), ast.Constant) and kw["weights_only"].value is True
                if not ok:
                    offenders.append(f"{path.relative_to(REPO)}:{node.lineno}")
            if path.is_relative_to(REPO / "deep6dpose") and owner in ("pickle", "dill", "joblib") and name in ("load", "loads"):
                offenders.append(f"{path.relative_to(REPO)}:{node.lineno} ({owner}.{name})")
    assert seen >= 2  # the scan does find the known (safe) calls in model.py and train.py
    assert not offenders, offenders
