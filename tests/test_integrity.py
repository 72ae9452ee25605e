"""Integrity: every file the project writes and later trusts is refused when a byte of it changes.

The corruption matrix: truncations and single-byte flips (random offsets, which mostly land in the
weights, plus the file's head and tail) of ONNX and TFLite artifacts, checkpoints and generated
datasets. Every corrupted copy must be refused with the named error; the untouched file loads.
"""

import json
import shutil

import numpy as np
import pytest

import lac
from lac.data.loading import DatasetError, load_singletask, verify_digests
from lac.data.names import dataset_files, parse
from lac.run import checkpoint
from lac.run.rundir import RunDir
from lac.run.train import restore
from lac.runtime import LoadError
from lac.runtime.backends import sidecar_path
from lac.runtime.integrity import ONNX_DIGEST_KEY, onnx_digest_state, seal_onnx

FLIPS = 200


def corruptions(data: bytes, seed: int, flips: int = FLIPS):
    """Truncations at 8 lengths and ``flips`` single-byte flips (random offsets, plus the first and last 16 bytes)."""
    rng = np.random.default_rng(seed)
    n = len(data)
    for cut in sorted({0, 1, n // 7, n // 3, n // 2, n - 100, n - 33, n - 1}):
        yield f"truncated to {cut}", data[:cut]
    offsets = np.concatenate([np.arange(16), np.arange(n - 16, n), rng.integers(16, n - 16, flips - 32)])
    for off in offsets:
        bad = bytearray(data)
        bad[off] ^= int(rng.integers(1, 256))
        yield f"byte {off} flipped", bytes(bad)


def test_onnx_corruption_matrix(exported_runs, tmp_path):
    src = exported_runs["lac-s"]["onnx"]
    good = lac.load(src)
    assert good.integrity == "verified"
    data = src.read_bytes()
    accepted = []
    for what, bad in corruptions(data, seed=1):
        path = tmp_path / "bad.onnx"
        path.write_bytes(bad)
        try:
            lac.load(path)
        except LoadError as e:
            assert "bad.onnx" in str(e)
        else:
            accepted.append(what)
    assert accepted == []


def test_onnx_artifact_is_one_ordinary_onnx_file(exported_runs):
    import onnx
    import onnxruntime as ort

    data = exported_runs["lac-s"]["onnx"].read_bytes()
    model = onnx.load_from_string(data)
    onnx.checker.check_model(model)
    keys = [p.key for p in model.metadata_props]
    assert keys == ["lac_policy", ONNX_DIGEST_KEY]
    ort.InferenceSession(data, providers=["CPUExecutionProvider"])  # opens without the runtime's help
    # Re-sealing what precedes the digest reproduces the file: the digest covers every byte before it.
    body = data[: data.rindex(ONNX_DIGEST_KEY.encode()) - 4]
    assert seal_onnx(body) == data and onnx_digest_state(data) == "ok"


def test_tflite_corruption_matrix(exported_runs, tmp_path):
    src = exported_runs["lac-s"]["tflite"]
    side = sidecar_path(src).read_text()
    assert lac.load(src).integrity == "verified"
    accepted = []
    for what, bad in corruptions(src.read_bytes(), seed=2):
        path = tmp_path / "bad.tflite"
        path.write_bytes(bad)
        sidecar_path(path).write_text(side)
        try:
            lac.load(path)
        except LoadError as e:
            assert "bad.tflite" in str(e)
        else:
            accepted.append(what)
    assert accepted == []


def test_tflite_description_corruption(exported_runs, tmp_path):
    """A flipped byte in the JSON description is refused, or leaves the parsed description unchanged."""
    src = exported_runs["lac-s"]["tflite"]
    original = json.loads(sidecar_path(src).read_text())
    text = sidecar_path(src).read_bytes()
    shutil.copy(src, tmp_path / "p.tflite")
    silent = []
    for what, bad in corruptions(text, seed=3, flips=100):
        sidecar_path(tmp_path / "p.tflite").write_bytes(bad)
        try:
            p = lac.load(tmp_path / "p.tflite")
        except LoadError:
            continue
        if json.loads(bad) != original:  # e.g. a space turned into a tab: same description
            silent.append(what)
        assert p.metadata == {k: v for k, v in original.items() if k != "description_sha256"}
    assert silent == []


def test_an_edited_description_is_refused(exported_runs, tmp_path):
    src = exported_runs["lac-s"]["tflite"]
    shutil.copy(src, tmp_path / "p.tflite")
    meta = json.loads(sidecar_path(src).read_text())
    meta["action_space"]["high"] = [2.0] * 5
    sidecar_path(tmp_path / "p.tflite").write_text(json.dumps(meta))
    with pytest.raises(LoadError, match="description_sha256 does not match"):
        lac.load(tmp_path / "p.tflite")


def test_no_verify_is_loud(exported_runs, tmp_path):
    data = bytearray(exported_runs["lac-s"]["onnx"].read_bytes())
    data[-5] ^= 0x01  # inside the digest itself: the model is intact
    (tmp_path / "d.onnx").write_bytes(bytes(data))
    with pytest.raises(LoadError, match="integrity check"):
        lac.load(tmp_path / "d.onnx")
    with pytest.warns(RuntimeWarning, match="integrity check skipped"):
        p = lac.load(tmp_path / "d.onnx", verify=False)
    assert p.integrity == "unverified" and p.act(np.zeros(55)).shape == (5,)


def test_an_onnx_file_without_its_digest_is_refused(exported_runs, tmp_path):
    data = exported_runs["lac-s"]["onnx"].read_bytes()
    body = data[: data.rindex(ONNX_DIGEST_KEY.encode()) - 4]
    (tmp_path / "stripped.onnx").write_bytes(body)
    with pytest.raises(LoadError, match="lacks the digest"):
        lac.load(tmp_path / "stripped.onnx")


def test_checkpoint_corruption_matrix(exported_runs, tmp_path):
    run_dir = exported_runs["lac-s"]["run_dir"]
    _, template, step, path = restore(run_dir, make_env=False)
    data = path.read_bytes()
    accepted = []
    ckpt_dir = tmp_path / "checkpoints"
    ckpt_dir.mkdir()
    target = ckpt_dir / path.name
    for what, bad in corruptions(data, seed=4, flips=120):
        target.write_bytes(bad)
        try:
            checkpoint.latest(ckpt_dir, template)
        except checkpoint.CheckpointError as e:
            assert path.name in str(e)
        else:
            accepted.append(what)
    assert accepted == []
    target.write_bytes(data)
    assert checkpoint.latest(ckpt_dir, template)[2] == step


def test_a_corrupted_latest_checkpoint_is_an_error_naming_the_older_one(tmp_path, tiny_data_dir):
    from lac.config import make_config
    from lac.run.train import train

    cfg = make_config(
        "tiny",
        env="puzzle-3x3-play-singletask-task1-v0",
        data_dir=str(tiny_data_dir),
        steps=20,
        eval_episodes=0,
        log_every=10,
        checkpoint_every=10,
        progress=False,
        batch_size=32,
    )
    run_dir = tmp_path / "run"
    train(cfg, run_dir=run_dir, log=lambda *_: None)
    ckpts = RunDir(run_dir).checkpoints()
    assert [p.name for p in ckpts] == ["ckpt_000000010.msgpack", "ckpt_000000020.msgpack"]
    data = bytearray(ckpts[-1].read_bytes())
    data[len(data) // 2] ^= 0x10
    ckpts[-1].write_bytes(bytes(data))
    with pytest.raises(checkpoint.CheckpointError, match=r"ckpt_000000020.*integrity check.*ckpt_000000010"):
        train(run_dir=run_dir, resume=True, steps=30, log=lambda *_: None)
    # the user's way out: resume from the older checkpoint by name
    summary = train(run_dir=run_dir, resume=True, steps=30, log=lambda *_: None, checkpoint_file=ckpts[0])
    assert summary["steps"] == 30
    names = [p.name for p in RunDir(run_dir).checkpoints()]
    assert (
        names[-1] == "ckpt_000000030.msgpack"
        and (run_dir / "checkpoints" / ".ckpt_000000020.msgpack.superseded").exists()
    )


def _copy_generated(src_dir, dst_dir):
    from lac.data.generate import provenance_path

    train, val = dataset_files(parse("puzzle-3x3-play-v0"), src_dir)
    for p in (train, val, provenance_path(train)):
        shutil.copy(p, dst_dir / p.name)
    return dataset_files(parse("puzzle-3x3-play-v0"), dst_dir)


def test_dataset_corruption_matrix(tiny_data_dir, tmp_path):
    train, val = _copy_generated(tiny_data_dir, tmp_path)
    assert verify_digests(train, val) == "verified"
    accepted = []
    for which in (train, val):
        data = which.read_bytes()
        for what, bad in corruptions(data, seed=5, flips=60):
            which.write_bytes(bad)
            try:
                verify_digests(train, val)
            except DatasetError as e:
                assert which.name in str(e) and "regenerate" in str(e)
            else:
                accepted.append(f"{which.name}: {what}")
        which.write_bytes(data)
    assert accepted == []


def test_a_corrupted_dataset_is_refused_before_training(tiny_data_dir, tmp_path):
    train, _ = _copy_generated(tiny_data_dir, tmp_path)
    data = bytearray(train.read_bytes())
    data[len(data) // 2] ^= 0x01
    train.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="failed its integrity check"):
        load_singletask("puzzle-3x3-play-singletask-task1-v0", tmp_path, make_env=False)


def test_a_format_1_artifact_without_digest_loads_with_a_warning(exported_runs, tmp_path):
    import onnx

    model = onnx.load(str(exported_runs["lac-s"]["onnx"]))
    meta = json.loads(model.metadata_props[0].value)
    meta["format_version"] = 1
    model.metadata_props[0].value = json.dumps(meta)
    del model.metadata_props[1]  # the digest entry
    (tmp_path / "v1.onnx").write_bytes(model.SerializeToString())
    with pytest.warns(RuntimeWarning, match="format-1 artifact without a digest"):
        p = lac.load(tmp_path / "v1.onnx")
    assert p.integrity == "legacy (no digest)"
    np.testing.assert_array_equal(p.act(np.ones(55)), lac.load(exported_runs["lac-s"]["onnx"]).act(np.ones(55)))


def test_a_tflite_export_killed_between_its_two_files_is_refused_not_served(exported_runs, tmp_path):
    """A .tflite artifact is two files (the model, then its description): a re-export killed between the two
    writes leaves one run's model beside another's description, which the loader refuses by name (re-exporting
    repairs it) instead of serving the model with a description that is not its own."""
    new_model = exported_runs["lac-l"]["tflite"].read_bytes()  # the new export's model, written first...
    old_side = sidecar_path(exported_runs["lac-s"]["tflite"]).read_text()  # ...beside the old description
    path = tmp_path / "policy.tflite"
    path.write_bytes(new_model)
    sidecar_path(path).write_text(old_side)
    with pytest.raises(LoadError, match="policy.tflite"):
        lac.load(path)
