"""The object-store mirror of the artifact store, on fsspec's in-memory file system."""

import json
import uuid

import fsspec
import pytest

from combou_core.errors import CombouError
from pipeline.remote import REMOTE_ENV, RemoteMirror, get_artifact, mirror_from_env
from pipeline.store import MANIFEST, ArtifactStore


@pytest.fixture()
def url():
    u = f"memory://combou-test/{uuid.uuid4().hex}"
    yield u
    fs, root = fsspec.core.url_to_fs(u)
    if fs.exists(root):
        fs.rm(root, recursive=True)


def _make(store: ArtifactStore, stage="train_combo", key="k" * 20, payload=b"weights") -> str:
    with store.writer(stage, key, {"version": 1, "config": {"a": 1}}) as out:
        (out / "policy.pt").write_bytes(payload)
        (out / "sub").mkdir()
        (out / "sub" / "history.json").write_text(json.dumps([{"epoch": 1}]))
    return key


def test_push_then_pull_on_another_machine_gives_the_same_artifact(tmp_path, url):
    a, b = ArtifactStore(tmp_path / "a"), ArtifactStore(tmp_path / "b")
    key = _make(a)
    ra, rb = RemoteMirror(url, a), RemoteMirror(url, b)
    assert not ra.has("train_combo", key) and rb.pull("train_combo", key) is None
    assert ra.push("train_combo", key) is True
    assert ra.push("train_combo", key) is False  # same entry already there
    art = rb.pull("train_combo", key)
    assert art is not None and art.path == b.entry_dir("train_combo", key)
    src = a.get("train_combo", key)
    assert art.manifest == src.manifest
    for name in ("policy.pt", "sub/history.json", MANIFEST):
        assert art.file(name).read_bytes() == src.file(name).read_bytes()
    assert b.get("train_combo", key) is not None  # verifies sizes and digests
    assert not [p for p in art.path.parent.iterdir() if p.name.startswith(".")]  # no temp dir left
    assert rb.pull("train_combo", key).path == art.path  # local now: no download


def test_push_without_manifest_is_invisible(tmp_path, url):
    """An interrupted push (files up, manifest not) is not an entry."""
    a, b = ArtifactStore(tmp_path / "a"), ArtifactStore(tmp_path / "b")
    key = _make(a)
    ra = RemoteMirror(url, a)
    ra.fs.put_file(str(a.get("train_combo", key).file("policy.pt")), ra.path("train_combo", key, "policy.pt"))
    assert not ra.has("train_combo", key)
    assert RemoteMirror(url, b).pull("train_combo", key) is None
    assert not b.entry_dir("train_combo", key).exists()


def test_corrupt_remote_entry_counts_as_absent_and_the_next_push_repairs_it(tmp_path, url):
    a, b = ArtifactStore(tmp_path / "a"), ArtifactStore(tmp_path / "b")
    key = _make(a)
    ra, rb = RemoteMirror(url, a), RemoteMirror(url, b)
    ra.push("train_combo", key)
    ra.fs.pipe_file(ra.path("train_combo", key, "policy.pt"), b"garbage")
    with pytest.warns(UserWarning, match="unusable"):
        assert rb.pull("train_combo", key) is None
    assert not b.entry_dir("train_combo", key).exists()
    # b recomputes the same work (same key, same files) and pushes: the remote entry is replaced.
    _make(b)
    assert rb.push("train_combo", key) is True
    c = ArtifactStore(tmp_path / "c")
    assert RemoteMirror(url, c).pull("train_combo", key) is not None


def test_env_and_fallback(tmp_path, url, monkeypatch):
    a, b = ArtifactStore(tmp_path / "a"), ArtifactStore(tmp_path / "b")
    key = _make(a)
    monkeypatch.delenv(REMOTE_ENV, raising=False)
    assert mirror_from_env(a) is None
    assert get_artifact(b, "train_combo", key) is None
    monkeypatch.setenv(REMOTE_ENV, url)
    m = mirror_from_env(a)
    assert isinstance(m, RemoteMirror)
    m.push("train_combo", key)
    assert get_artifact(b, "train_combo", key) is not None
    with pytest.raises(KeyError):
        m.push("train_combo", "missing")


@pytest.mark.parametrize("bad", ["nope://bucket/x", "s3://bucket/x"])
def test_unusable_url_is_a_clean_error(tmp_path, bad):
    try:
        import s3fs  # noqa: F401
        if bad.startswith("s3"):
            pytest.skip("s3fs is installed")
    except ImportError:
        pass
    with pytest.raises(CombouError, match=REMOTE_ENV):
        RemoteMirror(bad, ArtifactStore(tmp_path))


def test_a_second_store_pulls_every_stage_from_the_mirror(tmp_path, monkeypatch):
    """Two machines with separate disks and one object store: the second computes nothing."""
    from combou_core.variants import VARIANTS
    from pipeline.config import load_config
    from pipeline.plan import plan_run
    from pipeline.runner import run_plan
    from pipeline.stages import StageContext

    monkeypatch.setenv("COMBOU_REMOTE", "memory://combou-test-mirror-run-plan")
    cfg = load_config("smoke", overrides=("combo.epochs=1", "data.n_unlabeled=3000", "data.n_labeled=600"))
    results = {}
    for name in ("a", "b"):
        store = ArtifactStore(tmp_path / name)
        calls = plan_run(cfg, "hopper", VARIANTS["b1"], 0, store)
        results[name] = run_plan([calls["evaluate"]], StageContext(store, progress=False))
    assert not any(r.cached for r in results["a"])
    assert all(r.cached for r in results["b"])
    assert [r.key for r in results["a"]] == [r.key for r in results["b"]]
    combo_a = ArtifactStore(tmp_path / "a").get("train_combo", results["a"][-2].key)
    combo_b = ArtifactStore(tmp_path / "b").get("train_combo", results["b"][-2].key)
    assert combo_a.file("history.json").read_text() == combo_b.file("history.json").read_text()


def test_call_state_reads_the_store_the_mirror_and_checkpoints_and_writes_nothing(tmp_path, url):
    """What a dry run reports for a call: cached locally, in the mirror (pushed by another machine),
    resuming at its checkpoint's epoch (or from one that does not load), or to compute."""
    from combou_core.checkpoint import atomic_save
    from pipeline.runner import call_state
    from pipeline.stages import StageCall

    here, there = ArtifactStore(tmp_path / "here"), ArtifactStore(tmp_path / "there")
    call = StageCall("train_combo", {"a": 1})
    mirror = RemoteMirror(url, here)
    assert str(call_state(call, here, mirror)) == "to compute"
    ckpt = tmp_path / "here" / "scratch" / "train_combo" / call.key / "checkpoint.pt"
    ckpt.parent.mkdir(parents=True)
    atomic_save({"epoch": 7}, ckpt)
    assert str(call_state(call, here, mirror)) == "resumes at epoch 7"
    ckpt.write_bytes(b"not a checkpoint")
    state = call_state(call, here, mirror)
    assert (state.kind, state.epoch, str(state)) == ("resumes", None, "resumes from a checkpoint that does not load")
    _make(there, key=call.key)
    assert RemoteMirror(url, there).push("train_combo", call.key)
    files = sorted(p for p in (tmp_path / "here").rglob("*"))
    assert str(call_state(call, here, mirror)) == "in the mirror"
    assert str(call_state(call, here)) == "resumes from a checkpoint that does not load"  # no mirror given
    assert sorted(p for p in (tmp_path / "here").rglob("*")) == files  # nothing pulled
    assert str(call_state(call, there, mirror)) == "cached"
