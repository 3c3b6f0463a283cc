"""Shared pytest fixtures: a tiny synthetic BOP dataset (cube models) built with deep6dpose's own writers.

``tiny_bop`` writes ``<tmp>/tiny/{camera.json, models/, train/000000/}`` with three images of cube objects:
masks are the filled convex hulls of the projected cubes, occlusion is by depth order, and one instance per
image is completely hidden behind another (visib_fract 0, bbox_visib -1s). The fixture returns a
:class:`TinyBOP` record holding what was written, so tests compare what they read back against it.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest

from deep6dpose.data import bop
from bop_writer import SceneWriter

# the helpers other folders' tests share, importable by module name from any test (``from test_checkpoint import
# make_ckpt``: the checkpoint builders of tests/model/test_checkpoint.py)
sys.path.insert(0, str(Path(__file__).resolve().parent / "model"))

SHARED = Path(__file__).resolve().parents[2] / "shared"
LMO = SHARED / "data" / "lmo"

H, W = 120, 160
MIN_FREE_GB = 3.0  # one run of the suite leaves 1.6 GB under the temporary folder (measured 2026-12-15)
K_TINY = np.array([[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]])


def _free_disk_line() -> tuple[str, bool]:
    """(a line naming the free space where the tests write, whether it is under ``MIN_FREE_GB``)."""
    tmp = tempfile.gettempdir()
    free = shutil.disk_usage(tmp).free / 2**30
    return f"free disk space in {tmp}: {free:.1f} GiB", free < MIN_FREE_GB


def pytest_report_header(config: pytest.Config) -> str:
    return _free_disk_line()[0]


# Markers (registered in pyproject.toml): `pytest -m "not slow"` is the quick subset for development; CI runs
# everything. Whole modules are marked where every test pays for a browser, subprocess servers, signals sent to
# real CLI processes or concurrent app sessions. Single tests are marked by measurement: the functions whose calls
# (all parametrisations together) took 5 s or more under `pytest --durations=0`, run a few files at a time on the
# 2-core development machine while it was also training (load average 5-12), plus the DDP and CLI-subprocess
# tests of test_train. Re-measure and edit these lists when tests are added or become slow.
BROWSER_MODULES = {"test_browser"}  # drives Debian's chromium through playwright
SLOW_MODULES = BROWSER_MODULES | {
    "test_concurrency",  # eight app sessions on one predictor
    "test_interrupts",  # CLI subprocesses killed by signals, then resumed
    "test_network",  # streamlit and viser servers
}
SLOW_TESTS: dict[str, set[str]] = {
    "test_app": {
        "test_bundled_checkpoint_on_bundled_sample_end_to_end",
        "test_ground_truth_page_bundled_sample_metrics",
        "test_model_page_and_predict_with_real_checkpoint",
        "test_predict_bad_files_give_clear_errors",
        "test_predict_converts_grayscale_rgba_16bit_with_a_note",
        "test_predict_page_shows_overlay_table_downloads",
    },
    "test_bad_bop": {
        "test_bop_parsers_raise_only_bop_format_error",
        "test_evaluate_cli_refuses_bad_dataset_files",
        "test_ground_truth_page_bad_camera_file",
        "test_ground_truth_page_bad_gt_file_message_then_good_one",
        "test_predict_page_bad_camera_file_message_then_good_one",
    },
    "test_bad_checkpoints": {
        "test_cli_processes_exit_2_with_one_line",
        "test_malicious_pickles_are_live_but_never_run",
        "test_uploaded_bad_checkpoint_message",
    },
    "test_bad_corpus": {
        "test_committed_corpus_equals_generator_output",
    },
    "test_bad_images": {
        "test_predict_page_bad_image_message_then_good_image",
        "test_predict_page_converts_unusual_images",
    },
    "test_benchmarks": {
        "test_bench_app_one_upload",
        "test_bench_inference_busy_mode_reports_both_policies_and_cleans_up",
        "test_bench_inference_checkpoint_row_and_profile",
        "test_bench_inference_one_iteration",
        "test_bench_train_one_step",
    },
    "test_calibrate": {
        "test_calibrate_runs_the_real_network_end_to_end",
        "test_calibrated_checkpoint_changes_only_the_threshold",
    },
    "test_checkpoint": {
        "test_round_trip_gives_identical_outputs",
    },
    "test_evaluate": {
        "test_cli_errors_exit_nonzero_with_one_line",
        "test_rendered_gt_masks_agree_with_bbox_visib_on_lmo",
    },
    "test_figures": {
        "test_compare_draws_one_colour_per_report_and_names_a_bad_item",
    },
    "test_predictor": {
        "test_batch_and_threads_agree_with_single_calls",
    },
    "test_model": {
        "test_paper_preset_has_the_paper_structure",
        "test_training_steps_reduce_the_loss_and_overfit_the_pose",
    },
    "test_pose_stage": {
        "test_a_cache_larger_than_the_free_memory_is_noted_and_still_trains",
        "test_a_fresh_pose_branch_is_seeded_and_set_is_checked_by_name",
        "test_a_fresh_pose_branch_with_other_outputs_shares_the_cache_and_keeps_the_detector",
        "test_a_stopped_run_resumes_to_the_same_weights",
        "test_cached_features_are_what_the_pose_head_receives_at_inference",
        "test_features_are_memory_mapped_and_gathered_in_index_order",
        "test_only_the_pose_branch_is_trained_and_written_with_a_summary",
        "test_shards_of_other_weights_are_rebuilt_and_a_longer_data_list_reuses_them",
        "test_shards_without_their_features_file_are_rebuilt",
    },
    "test_renderer": {
        "test_torchvision_can_be_imported_after_a_renderer_exists",
    },
    "test_generator": {
        "test_blur_and_noise_options_take_effect",
        "test_cli_workers_resume_and_layout",
        "test_same_seed_same_sample",
    },
    "test_threads": {
        "test_import_sets_passive_before_torch_unless_the_user_chose",  # five Python subprocesses importing torch
    },
    "test_train": {
        "test_a_few_steps_write_a_usable_checkpoint_and_history",
        "test_a_signal_to_the_process_group_saves_before_stopping",
        "test_ddp_on_gloo_with_two_processes",
        "test_qat_fine_tune_writes_an_int8_checkpoint",
        "test_resume_after_sigkill_reaches_the_same_state",
        "test_stop_at_saves_a_resumable_state_on_the_full_schedule",
    },
}


@pytest.hookimpl(tryfirst=True)  # before `-m` deselects by these marks
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Apply the ``slow`` and ``browser`` marks of the lists above; warn about list entries no test matches."""
    found: dict[str, set[str]] = {}
    for item in items:
        module = Path(str(item.path)).stem
        name = getattr(item, "originalname", None) or item.name.split("[")[0]
        found.setdefault(module, set()).add(name)
        if module in BROWSER_MODULES:
            item.add_marker(pytest.mark.browser)
        if module in SLOW_MODULES or name in SLOW_TESTS.get(module, ()):
            item.add_marker(pytest.mark.slow)
    for module, names in SLOW_TESTS.items():
        if module in found and (stale := names - found[module]):
            # only when the module was collected in full: a -k or node-id selection leaves tests out on purpose
            if not config.getoption("keyword") and not any("::" in a for a in config.args):
                warnings.warn(pytest.PytestWarning(f"tests/conftest.py SLOW_TESTS names tests that {module} no longer "
                                                   f"has: {', '.join(sorted(stale))}"))


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    """A full disk makes many tests fail at once with I/O errors far from their cause (it happened to CI once):
    when space is short at the end of the run, say so last, where it is read (also under ``-q``)."""
    line, low = _free_disk_line()
    if low:
        terminalreporter.write_line(f"WARNING: {line}, under {MIN_FREE_GB:.0f} GiB: failures with 'No space left on "
                                    "device' come from the disk, not from the code", yellow=True, bold=True)


def cube_mesh(size: float) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned cube centred at the origin: vertices (8, 3) mm, faces (12, 3) outward-facing."""
    s = size / 2
    v = np.array([[x, y, z] for x in (-s, s) for y in (-s, s) for z in (-s, s)], dtype=np.float64)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], dtype=np.int64)
    return v, f


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A random rotation (3, 3): a normalised Gaussian quaternion (uniform on SO(3)) as a matrix."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def rot(axis: str, deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def silhouette(vertices: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, shape=(H, W)) -> np.ndarray:
    """(H, W) bool filled convex hull of the projected vertices (exact for a convex model)."""
    cam = vertices @ R.T + t
    uv = cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    hull = cv2.convexHull(np.round(uv * 16).astype(np.int32))
    m = np.zeros(shape, np.uint8)
    cv2.fillConvexPoly(m, hull, 1, lineType=cv2.LINE_8, shift=4)
    return m.astype(bool)


@dataclass
class TinyBOP:
    root: Path
    split_dir: Path
    models_info: dict
    meshes: dict
    # per im_id: instances (obj_id, cam_R_m2c, cam_t_m2c), full masks, visible masks, K, rgb
    images: dict = field(default_factory=dict)


def make_tiny_bop(root: Path, image_ext: str = ".png") -> TinyBOP:
    models_dir = root / "models"
    sizes = {1: 40.0, 2: 30.0, 3: 24.0}
    meshes, infos = {}, {}
    for obj_id, size in sizes.items():
        v, f = cube_mesh(size)
        colors = np.tile(np.array([[60 * obj_id, 255 - 60 * obj_id, 128]], np.uint8), (len(v), 1))
        bop.save_ply(models_dir / f"obj_{obj_id:06d}.ply", v, f, colors=colors)
        meshes[obj_id] = (v, f)
        infos[obj_id] = bop.model_info_from_vertices(v)
    infos[3]["symmetries_discrete"] = [np.block([[rot("z", 90), np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]])]
    infos[2]["symmetries_continuous"] = [{"axis": np.array([0.0, 0.0, 1.0]), "offset": np.zeros(3)}]
    bop.save_models_info(models_dir / "models_info.json", infos)
    bop.save_camera(root / "camera.json", K_TINY, W, H)

    split_dir = root / "train"
    tiny = TinyBOP(root, split_dir, infos, meshes)
    rng = np.random.default_rng(0)
    scenes = {
        0: [(1, rot("x", 30) @ rot("y", 20), [-40.0, 0.0, 400.0]), (2, rot("z", 45), [40.0, 10.0, 350.0]),
            (3, np.eye(3), [-40.0, 0.0, 600.0])],  # obj 3 hidden behind obj 1
        4: [(2, rot("y", 60), [0.0, 0.0, 300.0]), (1, rot("x", -20), [60.0, -40.0, 500.0]),
            (3, rot("z", 10), [0.0, 0.0, 700.0])],  # obj 3 hidden behind obj 2
        7: [(1, rot("z", 120) @ rot("x", 80), [10.0, 5.0, 450.0]), (3, rot("y", 15), [-10.0, 0.0, 900.0])],
    }
    with SceneWriter(split_dir, 0, image_ext=image_ext) as w:
        for im_id, insts in scenes.items():
            full = [silhouette(meshes[o][0], R, np.array(t), K_TINY) for o, R, t in insts]
            order = np.argsort([t[2] for _, _, t in insts])  # near to far
            taken = np.zeros((H, W), bool)
            visib = [None] * len(insts)
            for k in order:
                visib[k] = full[k] & ~taken
                taken |= full[k]
            rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
            instances = [{"obj_id": o, "cam_R_m2c": R, "cam_t_m2c": np.array(t)} for o, R, t in insts]
            w.add_image(im_id, rgb, K_TINY, instances, masks=full, masks_visib=visib)
            tiny.images[im_id] = {"instances": instances, "masks": full, "masks_visib": visib, "K": K_TINY, "rgb": rgb}
    return tiny


def write_untrained_checkpoint(path: Path, classes: list[tuple[int, str]], models_info: dict, K: np.ndarray,
                               image_size: tuple[int, int], summary: dict | None = None, imagenet: bool = False,
                               float32: bool = False, seed: int = 0) -> Path:
    """Write a real, untrained ``fast``-preset checkpoint through the library (deterministic for a seed).

    ``imagenet``: start the backbone from the offline ImageNet weights (else random); ``float32``: lossless
    storage (else fp16, as the bundled checkpoints).
    """
    import torch

    from deep6dpose.model.checkpoint import Checkpoint, save_checkpoint
    from deep6dpose.model.config import fast_config
    from deep6dpose.model.network import build_model

    torch.manual_seed(seed)
    cfg = fast_config() if imagenet else fast_config().replace(backbone_weights=None)
    model = build_model(cfg, num_classes=len(classes))
    save_checkpoint(path, Checkpoint(model.state_dict(), cfg, list(classes), dict(models_info), np.asarray(K),
                                     image_size, summary or {}),
                    dtype=torch.float32 if float32 else torch.float16)
    return path


@pytest.fixture
def tiny_bop(tmp_path: Path) -> TinyBOP:
    """A tiny BOP dataset (3 cube models, 1 scene, im_ids 0, 4, 7) in a temporary folder."""
    return make_tiny_bop(tmp_path / "tiny")


@pytest.fixture
def lmo_dir() -> Path:
    """The LM-O BOP19 test subset in ``../shared``; skips the test when absent."""
    if not (LMO / "test").is_dir():
        pytest.skip("../shared/data/lmo is absent")
    return LMO


@pytest.fixture(autouse=True)
def _data_roots_with_the_temporary_folder(monkeypatch):
    """The app's folder inputs read only inside the data roots (deep6dpose.app.roots): the tests' datasets live
    under the temporary folder, so it is one of them here, beside the defaults."""
    import os

    from deep6dpose.app.roots import ROOTS_ENV

    if ROOTS_ENV not in os.environ:
        repo = Path(__file__).resolve().parents[1]
        roots = [tempfile.gettempdir(), str(repo / "assets"), str(repo), str(SHARED / "data")]
        monkeypatch.setenv(ROOTS_ENV, os.pathsep.join(roots))
