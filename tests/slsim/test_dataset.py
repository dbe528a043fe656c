"""Datasets: a sweep into a Zarr store, reproducible per frame, identical for any executor, resumable."""
from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest

import slsim
import slsim.dataset
from slsim import cli
from slsim.dataset import frame_name, render_frame
from slsim.sweep import frame_config, load_sweep

REPO = Path(__file__).resolve().parents[2]
N_FRAMES = 16
# 64 x 48 px, 1 spp: ~0.1 s per frame; both scenes, both cameras, damaged fibres and scene overrides
SWEEP = f"""
name = "test-sweep"
seed = 7
frames = {N_FRAMES}

[[scene]]
file = "{REPO / 'scenes' / 'plane.toml'}"

[[scene]]
file = "{REPO / 'scenes' / 'sphere.toml'}"

[camera]
sensor = "icx204_endoscope"
width_px = 64
height_px = 48

[render]
spp = 1

[projector]
damaged_transmission = 0.1

[[parameter]]
path = "camera.filters"
choice = ["rgb", "ms8"]

[[parameter]]
path = "projector.damaged_fibre_count"
choice = [0, 2]

[[parameter]]
path = "scene.shape[0].center_mm[2]"
uniform = [90.0, 115.0]
scenes = ["plane"]

[[parameter]]
path = "scene.rig.projector_roll_deg"
normal = [0.0, 20.0]
clip = [-30.0, 30.0]
"""


def _slsim(*args, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "slsim.cli", *map(str, args)], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def _digests(store: Path) -> dict[str, str]:
    manifest = json.loads((store / "zarr.json").read_text())["attributes"]["manifest"]
    return {name: entry.get("sha256") for name, entry in manifest["frames"].items()}


@pytest.fixture(scope="module")
def sweep_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("sweep") / "sweep.toml"
    path.write_text(SWEEP)
    return path


@pytest.fixture(scope="module")
def reference(sweep_file, tmp_path_factory) -> Path:
    """The sweep rendered by one local worker process."""
    store = tmp_path_factory.mktemp("reference") / "store"
    run = _slsim("dataset", "render", sweep_file, "--out", store, "--workers", "1")
    assert run.returncode == 0, run.stderr
    assert f"{N_FRAMES}/{N_FRAMES} frames complete, 0 failed, 0 missing" in run.stdout
    assert f"{N_FRAMES}/{N_FRAMES} frames" in run.stderr and "frames/s" in run.stderr  # progress display
    return store


def test_sweep_gives_a_complete_verified_store_with_indexing_and_batches(reference, sweep_file):
    names = [frame_name(i, N_FRAMES) for i in range(N_FRAMES)]
    assert sorted(p.name for p in (reference / "frames").iterdir() if p.is_dir()) == names
    assert set(_digests(reference)) == set(names) and all(_digests(reference).values())
    run = _slsim("dataset", "verify", reference)
    assert run.returncode == 0 and "16/16 frames verified" in run.stdout and "OK" in run.stdout, run.stderr

    ds = slsim.open_dataset(reference)
    assert len(ds) == N_FRAMES and list(ds.indices) == list(range(N_FRAMES)) and ds.failed == {}
    sweep = load_sweep(sweep_file)
    cameras = set()
    for position, frame in enumerate(ds):
        config = frame_config(sweep, position)
        assert frame.record["dataset"]["config"] == config  # the stored configuration is the pure one
        channels = 3 if config["camera"]["filters"] == "rgb" else 8
        cameras.add(channels)
        assert frame.image.shape == (48, 64, channels) and frame.image_dn.shape == (48, 64, channels)
        assert frame.label.shape == (48, 64) and frame.depth_mm.dtype == np.float32
        assert set(frame.spots) >= {"fibre_id", "u_px", "v_px", "status"} and len(frame.spots["u_px"]) == 127
        assert frame.record["render"]["seed"] == config["render"]["seed"]
        damaged = frame.record["projector"]["damaged_fibres"]
        assert [f for f, _ in damaged] == config["projector"]["drawn_damaged_fibres"]
    assert cameras == {3, 8}  # the camera choice was sampled both ways

    batches = list(ds.batches(5, keys=("label", "spots/u_px", "depth_mm"), shuffle=True, seed=1))
    assert [len(b["index"]) for b in batches] == [5, 5, 5, 1]
    assert sorted(np.concatenate([b["index"] for b in batches])) == list(range(N_FRAMES))
    first = batches[0]
    assert first["label"].shape == (5, 48, 64) and first["spots/u_px"].shape == (5, 127)
    np.testing.assert_array_equal(first["label"][0], ds[int(first["index"][0])].label)
    assert len(list(ds.batches(5, keys=("label",), drop_last=True))) == 3
    with pytest.raises(ValueError, match="differ in shape"):  # rgb and ms8 frames do not stack
        list(ds.batches(N_FRAMES, keys=("image",)))


def test_frame_rendered_alone_equals_the_stored_frame(reference, sweep_file, variant):
    sweep = load_sweep(sweep_file)
    ds = slsim.open_dataset(reference)
    for index in (3, 10):
        alone = render_frame(sweep, index)
        stored = ds[index]
        for name in ("image", "image_dn", "raw_dn", "depth_mm", "normal", "label", "exposure_s"):
            np.testing.assert_array_equal(getattr(alone, name), getattr(stored, name), err_msg=name)
        for column, values in alone.spots.items():
            np.testing.assert_array_equal(values, stored.spots[column], err_msg=column)
        assert alone.calibration == stored.calibration


def test_two_workers_give_identical_checksums(reference, sweep_file, tmp_path):
    run = _slsim("dataset", "render", sweep_file, "--out", tmp_path / "store", "--workers", "2")
    assert run.returncode == 0, run.stderr
    assert _digests(tmp_path / "store") == _digests(reference)


def test_dask_cluster_gives_an_identical_store(reference, sweep_file, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        run = _slsim("dataset", "render", sweep_file, "--out", tmp_path / "store", "--scheduler", cluster.scheduler_address)
    assert run.returncode == 0, run.stderr
    assert _digests(tmp_path / "store") == _digests(reference)
    pids = {json.loads((p / "zarr.json").read_text())["attributes"]["run"]["pid"]
            for p in (tmp_path / "store" / "frames").iterdir() if p.is_dir()}
    assert len(pids) == 2  # both cluster workers wrote frames


def _pool_workers(pid: int) -> list[psutil.Process]:
    return [p for p in psutil.Process(pid).children(recursive=True) if "spawn_main" in " ".join(p.cmdline())]


def test_killed_worker_then_resume_renders_exactly_the_missing_frames(reference, sweep_file, tmp_path):
    store = tmp_path / "store"
    proc = subprocess.Popen([sys.executable, "-m", "slsim.cli", "dataset", "render", sweep_file, "--out", store,
                             "--workers", "1"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        done = [p for p in (store / "frames").glob("0*")] if (store / "frames").is_dir() else []
        if len(done) >= 3:
            break
        time.sleep(0.02)
    workers = _pool_workers(proc.pid)
    assert workers, "the run ended before a worker could be killed"
    for worker in workers:
        worker.send_signal(signal.SIGKILL)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 1 and "worker process died" in stderr and "--resume" in stderr, stderr
    complete_before = len([p for p in (store / "frames").iterdir() if p.is_dir()])
    assert 3 <= complete_before < N_FRAMES

    run = _slsim("dataset", "render", sweep_file, "--out", store, "--resume")
    assert run.returncode == 0, run.stderr
    assert f"this run: {N_FRAMES - complete_before} frames" in run.stdout  # exactly the missing ones
    assert _slsim("dataset", "verify", store).returncode == 0
    assert not [p for p in (store / "partial").iterdir() if p.is_dir()]
    assert _digests(store) == _digests(reference)  # none missing, none rendered twice differently


def test_failing_frame_is_recorded_and_the_others_complete(sweep_file, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(sweep_file.read_text().replace(f"frames = {N_FRAMES}", "frames = 6") + """
[[parameter]]
path = "scene.rig.projector_toe_in_deg"
choice = [12.5, 60.0]   # 60 deg is outside the rig's 45 deg limit
""")
    sweep = load_sweep(bad)
    expected = {i for i in range(6) if frame_config(sweep, i)["scene"]["rig"]["projector_toe_in_deg"] == 60.0}
    assert 0 < len(expected) < 6
    store = tmp_path / "store"
    run = _slsim("dataset", "render", bad, "--out", store, "--scheduler", "local-dask", "--workers", "1")
    assert run.returncode == 1, run.stderr  # the run went on, and says that frames failed
    assert f"{6 - len(expected)}/6 frames complete, {len(expected)} failed" in run.stdout
    ds = slsim.open_dataset(store)
    assert set(ds.failed) == expected and set(ds.indices) == set(range(6)) - expected
    for index, error in ds.failed.items():
        assert f"frame {index}" in error and "rig.projector_toe_in_deg" in error and "45" in error
    check = _slsim("dataset", "verify", store)
    assert check.returncode == 0 and "recorded as failed" in check.stderr


def test_store_opens_with_zarr_alone(reference):
    script = f"""
import json, sys
import zarr
root = zarr.open_group({str(reference)!r}, mode="r")
names = sorted(root["frames"].group_keys())
frame = root["frames"][names[4]]
out = {{"names": names, "status": root.attrs["manifest"]["frames"][names[4]]["status"],
       "image_sum": float(frame["image"][...].sum()), "u_px": frame["spots/u_px"][...].tolist(),
       "spot_status": [str(s) for s in frame["spots/status"][...]], "seed": frame.attrs["config"]["render"]["seed"],
       "K": frame.attrs["calibration"]["K"], "slsim_imported": any(m.startswith("slsim") for m in sys.modules)}}
print(json.dumps(out))
"""
    run = subprocess.run([sys.executable, "-W", "error::UserWarning", "-c", script], capture_output=True, text=True,
                         timeout=120, cwd="/")
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    assert not out["slsim_imported"] and out["status"] == "complete" and len(out["names"]) == N_FRAMES
    frame = slsim.open_dataset(reference)[4]
    assert out["image_sum"] == pytest.approx(float(frame.image.sum()), rel=1e-6)
    np.testing.assert_array_equal(out["u_px"], frame.spots["u_px"])
    assert out["spot_status"] == list(frame.spots["status"]) and out["K"] == frame.calibration["K"]
    assert out["seed"] == frame.record["render"]["seed"]


def test_verify_names_corrupted_and_missing_frames(reference, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(reference, store)
    chunk = next((store / "frames" / frame_name(3, N_FRAMES) / "label").rglob("c/*/*"))
    chunk.write_bytes(chunk.read_bytes()[::-1])
    shutil.rmtree(store / "frames" / frame_name(5, N_FRAMES))
    run = _slsim("dataset", "verify", store)
    assert run.returncode == 1 and "FAILED" in run.stdout
    assert "frame 000003" in run.stderr and "1 frames missing: 000005" in run.stderr, run.stderr


def test_the_old_spelling_still_renders_with_a_deprecation_message(reference, sweep_file, tmp_path, capsys):
    """``slsim dataset SWEEP.toml`` (before ``dataset render``) is ``dataset render``, with a note."""
    store = tmp_path / "store"
    shutil.copytree(reference, store)
    assert cli.main(["dataset", str(sweep_file), "--out", str(store), "--resume"]) == 0
    out = capsys.readouterr()
    assert "this run: 0 frames" in out.out and "deprecated: use 'slsim dataset render SWEEP.toml'" in out.err


def test_a_sweep_named_verify_can_be_rendered(sweep_file, tmp_path, capsys):
    """Real subcommands: a sweep file called ``verify`` is a sweep, not the verify command."""
    named = tmp_path / "verify"
    named.write_text(sweep_file.read_text())
    assert cli.main(["dataset", "render", str(named), "--out", str(tmp_path / "no_store"), "--resume",
                     "--force"]) == 2  # parsed as a sweep to render: refused for its options, not as a command
    assert "choose one" in capsys.readouterr().err


def test_resume_of_a_complete_store_renders_nothing_and_other_sweeps_are_refused(reference, sweep_file, tmp_path,
                                                                                 capsys):
    store = tmp_path / "store"
    shutil.copytree(reference, store)
    assert cli.main(["dataset", "render", str(sweep_file), "--out", str(store), "--resume"]) == 0
    assert "this run: 0 frames" in capsys.readouterr().out
    other = tmp_path / "other.toml"
    other.write_text(sweep_file.read_text().replace("seed = 7", "seed = 8"))
    for args, expected in ((["--resume"], "made by another sweep"), ([], "already exists"),
                           (["--resume", "--force"], "choose one")):
        assert cli.main(["dataset", "render", str(other), "--out", str(store), *args]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("slsim: error: ") and expected in lines[0], lines
    assert _digests(store) == _digests(reference)  # untouched


BAD_SWEEPS = {
    "missing field": (lambda t: t.replace(f"frames = {N_FRAMES}", ""), ("sweep.toml", "frames", "missing")),
    "misspelt field": (lambda t: t.replace("seed = 7", "seeds = 7"), ("sweep.toml", "seeds", "did you mean 'seed'")),
    "no distribution": (lambda t: t.replace("uniform = [90.0, 115.0]", "uniformly = [90.0, 115.0]"),
                        ("parameter[2]", "exactly one distribution")),
    "misspelt scene path": (lambda t: t.replace("center_mm[2]", "centre_mm[2]"),
                            ("parameter[2].path", "centre_mm", "is not in the base table")),
    "misspelt scene field": (lambda t: t.replace("rig.projector_roll_deg", "rig.projector_rol_deg"),
                             ("parameter[3].path", "rig.projector_rol_deg", "did you mean 'projector_roll_deg'")),
    "index out of range": (lambda t: t.replace("shape[0].center_mm[2]", "shape[4].center_mm[2]"),
                           ("parameter[2].path", "no index [4]")),
    "uniform bounds": (lambda t: t.replace("[90.0, 115.0]", "[115.0, 90.0]"), ("parameter[2].uniform", "low <= high")),
    "weights": (lambda t: t.replace('choice = ["rgb", "ms8"]', 'choice = ["rgb", "ms8"]\nweights = [1.0]'),
                ("parameter[0].weights", "one per choice")),
    "section key": (lambda t: t.replace('path = "camera.filters"', 'path = "camera.filter"'),
                    ("parameter[0].path", "did you mean 'filters'")),
    "render seed": (lambda t: t.replace("spp = 1", "spp = 1\nseed = 3"), ("render.seed", "derived")),
    "scene file": (lambda t: t.replace("plane.toml", "planet.toml"), ("scene[0].file", "planet.toml", "not found")),
    "unknown camera": (lambda t: t.replace('choice = ["rgb", "ms8"]', 'choice = ["rgbx", "ms8"]'),
                       ("parameter[0].path", "rgbx")),
    "bad toml": (lambda t: t + "\n[[parameter]\n", ("sweep.toml", "not valid TOML")),
    "workers": (None, ("--workers", "0")),
}


@pytest.mark.parametrize("case", sorted(BAD_SWEEPS))
def test_bad_sweep_input_gives_one_clear_error_line(case, sweep_file, tmp_path, capsys):
    edit, expected = BAD_SWEEPS[case]
    path = tmp_path / "sweep.toml"
    path.write_text(sweep_file.read_text() if edit is None else edit(sweep_file.read_text()))
    store = tmp_path / "store"
    args = ["dataset", "render", str(path), "--out", str(store)]
    if edit is None:
        with pytest.raises(SystemExit) as exit_info:
            cli.main([*args, "--workers", "0"])
        code, lines = exit_info.value.code, capsys.readouterr().err.strip().splitlines()[-1:]  # after the usage
    else:
        code, lines = cli.main(args), capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1, lines
    for word in expected:
        assert word in lines[0], (word, lines[0])
    assert not store.exists()


def test_a_second_driver_on_one_store_is_refused_and_the_first_completes(reference, sweep_file, tmp_path):
    """Two drivers on one store: the second (a fresh run, a --resume, a --force) is refused naming the
    holder's pid and host, and the first's store verifies."""
    store = tmp_path / "store"
    first = subprocess.Popen([sys.executable, "-m", "slsim.cli", "dataset", "render", sweep_file, "--out", store,
                              "--workers", "1"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (store / ".lock").is_file() and time.monotonic() < deadline and first.poll() is None:
        time.sleep(0.01)
    assert (store / ".lock").is_file(), "the first run never took the lock"
    for extra in ([], ["--resume"], ["--force"]):
        second = _slsim("dataset", "render", sweep_file, "--out", store, *extra)
        lines = [line for line in second.stderr.splitlines() if line.strip()]
        assert second.returncode == 2 and len(lines) == 1, second.stderr
        assert "in use by another run" in lines[0] and f"pid {first.pid}" in lines[0], lines[0]
    out, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    assert not (store / ".lock").exists()
    assert _slsim("dataset", "verify", store).returncode == 0
    assert _digests(store) == _digests(reference)


def test_a_stale_lock_of_a_dead_process_is_taken_over(reference, sweep_file, tmp_path):
    import socket

    store = tmp_path / "store"
    shutil.copytree(reference, store)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (store / ".lock").write_text(json.dumps({"pid": int(dead.stdout), "host": socket.gethostname(),
                                             "started_utc": "2026-01-01T00:00:00+00:00"}))
    run = _slsim("dataset", "render", sweep_file, "--out", store, "--resume")
    assert run.returncode == 0 and "this run: 0 frames" in run.stdout, run.stderr


def test_a_damaged_chunk_is_named_by_the_reader_repaired_by_resume_and_then_verifies(reference, sweep_file, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(reference, store)
    name = frame_name(3, N_FRAMES)
    next((store / "frames" / name / "label").rglob("c/*/*")).unlink()  # a chunk deleted: it reads as zeros
    ds = slsim.open_dataset(store)
    position = int(np.flatnonzero(ds.indices == 3)[0])
    with pytest.raises(slsim.dataset.StoreError, match=rf"frame {name}: array label: checksum mismatch.*--resume"):
        ds[position]
    with pytest.raises(slsim.dataset.StoreError, match=rf"frame {name}"):
        ds.read(position, ["label"])
    assert slsim.open_dataset(store, verify=False)[position].label.max() == 0  # what an unverified read returns
    run = _slsim("dataset", "render", sweep_file, "--out", store, "--resume")
    assert run.returncode == 0, run.stderr
    assert "this run: 1 frames" in run.stdout and f"frame {name} was damaged" in run.stderr
    assert _slsim("dataset", "verify", store).returncode == 0
    assert _digests(store) == _digests(reference)
    np.testing.assert_array_equal(slsim.open_dataset(store)[position].label, slsim.open_dataset(reference)[position].label)


def test_a_store_with_a_foreign_codec_is_refused_when_opened(reference, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(reference, store)
    meta_path = store / "frames" / frame_name(2, N_FRAMES) / "image" / "zarr.json"
    meta = json.loads(meta_path.read_text())
    meta["codecs"].append({"name": "pickle", "configuration": {}})
    meta_path.write_text(json.dumps(meta))
    ds = slsim.open_dataset(store)
    with pytest.raises(slsim.dataset.StoreError, match=r"image: uses codec 'pickle'"):
        ds[int(np.flatnonzero(ds.indices == 2)[0])]
    run = _slsim("dataset", "verify", store)
    assert run.returncode == 2 and "codec 'pickle'" in run.stderr


def test_a_full_disk_while_a_frame_is_written_leaves_no_partial_frame_and_records_the_failure(sweep_file, tmp_path,
                                                                                            monkeypatch):
    """ENOSPC in the middle of a frame's write (fault injected into the array writes): the frame is
    recorded as failed, nothing of it stays under frames/ or partial/, and the others complete."""
    import errno

    import zarr

    from slsim.dataset import render_task

    sweep = load_sweep(sweep_file)
    store = tmp_path / "store"
    monkeypatch.chdir(tmp_path)
    from slsim.dataset.store import lock_store, prepare_store

    with lock_store(store):
        prepare_store(store, sweep, resuming=False)
    real = zarr.Group.create_array
    calls = {"n": 0}

    def full_disk(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:  # the third array of the first frame
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(zarr.Group, "create_array", full_disk)
    results = [render_task(sweep, str(store), index) for index in (0, 1)]
    assert results[0]["status"] == "failed" and "No space left on device" in results[0]["error"]
    assert results[1]["status"] == "complete"
    assert not (store / "frames" / frame_name(0, N_FRAMES)).exists()
    assert (store / "failed" / frame_name(0, N_FRAMES)).is_dir()
    assert not [p for p in (store / "partial").iterdir() if p.is_dir()]
