"""TokenCache: hit / miss / invalidation on dataset or encoder change, persistence, robustness."""

import json

import pytest
import torch
from tensordict import TensorDict

from tclewm_rl.trainers.token_cache import TokenCache, encode_frames, file_digest, key_digest


class CountingCompute:
    """A real compute function (deterministic tokens from a seed) that counts its calls."""

    def __init__(self, seed=0, n=10):
        self.seed, self.n, self.calls = seed, n, 0

    def __call__(self):
        self.calls += 1
        g = torch.Generator().manual_seed(self.seed)
        return torch.randn(self.n, 34, 8, generator=g)


def _parts(dataset="d0", encoder="e0"):
    return {"dataset": "/data/spatial", "manifest_sha256": dataset, "encoder_sha256": encoder, "grid": 4}


def test_miss_then_hit_and_persistence_across_instances(tmp_path):
    fn = CountingCompute()
    cache = TokenCache(tmp_path)
    a = cache.get_or_compute(_parts(), fn, name="spatial")
    b = cache.get_or_compute(_parts(), fn, name="spatial")
    assert fn.calls == 1 and (cache.misses, cache.hits) == (1, 1)
    assert torch.equal(a, fn()) and torch.equal(a, b)
    fn.calls = 0
    c = TokenCache(tmp_path).get_or_compute(_parts(), fn, name="spatial")  # a new process, same folder
    assert fn.calls == 0 and torch.equal(c, a)


@pytest.mark.parametrize("changed", ["dataset", "encoder"])
def test_change_of_dataset_or_encoder_invalidates(tmp_path, changed):
    cache = TokenCache(tmp_path)
    old = CountingCompute(seed=0)
    cache.get_or_compute(_parts(), old, name="spatial")
    new = CountingCompute(seed=1)
    parts = _parts(dataset="d1") if changed == "dataset" else _parts(encoder="e1")
    value = cache.get_or_compute(parts, new, name="spatial")
    assert new.calls == 1 and torch.equal(value, new())
    assert len(cache.entries("spatial")) == 1  # the stale entry is gone
    assert cache.get(_parts(), name="spatial") is None
    cache.get_or_compute(parts, new, name="spatial")
    assert new.calls == 2  # the call inside the equality check above, not a recompute


def test_names_are_independent_and_evict_stale_false_keeps_versions(tmp_path):
    cache = TokenCache(tmp_path)
    cache.get_or_compute(_parts(), CountingCompute(), name="spatial")
    cache.get_or_compute(_parts(), CountingCompute(), name="goal")
    cache.get_or_compute(_parts(encoder="e1"), CountingCompute(), name="goal", evict_stale=False)
    assert len(cache.entries("spatial")) == 1 and len(cache.entries("goal")) == 2
    assert cache.invalidate(name="goal") == 2 and len(cache.entries()) == 1
    assert cache.invalidate(_parts(), name="spatial") == 1 and cache.entries() == []


def test_returned_memmap_is_copy_on_write(tmp_path):
    cache = TokenCache(tmp_path)
    fn = CountingCompute()
    a = cache.get_or_compute(_parts(), fn)
    a.zero_()
    assert torch.equal(cache.get_or_compute(_parts(), fn), fn())


def test_tensordict_values(tmp_path):
    cache = TokenCache(tmp_path)

    def compute():
        return TensorDict({"tokens": torch.randn(5, 34, 8).half(), "frame": torch.arange(5)}, [5])

    a = cache.get_or_compute(_parts(), compute)
    b = cache.get_or_compute(_parts(), lambda: pytest.fail("should be a hit"))
    assert b.batch_size == (5,) and b["tokens"].dtype == torch.float16
    assert torch.equal(a["tokens"], b["tokens"]) and torch.equal(b["frame"], torch.arange(5))
    b["frame"].zero_()  # copy-on-write here too
    assert torch.equal(cache.get(_parts())["frame"], torch.arange(5))


def test_broken_or_incomplete_entries_are_recomputed(tmp_path):
    cache = TokenCache(tmp_path)
    fn = CountingCompute()
    cache.get_or_compute(_parts(), fn)
    d = cache.entry_dir(_parts())
    (d / "data.memmap").write_bytes(b"short")  # truncated data file
    assert torch.equal(cache.get_or_compute(_parts(), fn), fn()) and fn.calls == 3
    (d / "meta.json").write_text("{not json")
    cache.get_or_compute(_parts(), fn)
    assert fn.calls == 4
    meta = json.loads((d / "meta.json").read_text())
    assert meta["key_parts"] == _parts() and meta["shape"] == [10, 34, 8]
    (d / "meta.json").unlink()  # an interrupted write: no meta, so not an entry
    assert cache.entries() == [] and cache.get(_parts()) is None


def test_bad_arguments(tmp_path):
    cache = TokenCache(tmp_path)
    with pytest.raises(TypeError, match="JSON"):
        cache.get_or_compute({"encoder": torch.zeros(1)}, CountingCompute())
    with pytest.raises(TypeError, match="Tensor or a TensorDict"):
        cache.get_or_compute(_parts(), lambda: [1, 2])
    with pytest.raises(ValueError, match="name"):
        cache.get_or_compute(_parts(), CountingCompute(), name="a/b")
    with pytest.raises(ValueError, match="non-empty"):
        key_digest({})


def test_file_digest_tracks_content(tmp_path):
    p = tmp_path / "encoder.pt"
    torch.save({"w": torch.ones(3)}, p)
    d0 = file_digest(p)
    assert d0 == file_digest(p)
    torch.save({"w": torch.zeros(3)}, p)
    assert file_digest(p) != d0
    with pytest.raises(FileNotFoundError):
        file_digest(tmp_path / "missing.pt")


def test_encode_frames_with_the_policy_encoder_feeds_the_cache(tmp_path):
    """The intended use: cache the pooled tokens of every frame, computed by the policy's frozen
    encoder path, and read them back instead of re-encoding."""
    from tclewm_rl import keys
    from tclewm_rl.modules.dit_policy import DiTHeadConfig
    from tclewm_rl.modules.policy import make_bc_policy

    class MeanPatchEncoder(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.proj = torch.nn.Conv2d(3, 8, 4, stride=4)

        def encode_tokens(self, pixels):
            x = torch.stack([pixels[c].float() / 255 for c in keys.CAMERAS], 1)  # [N, V, 3, H, W]
            f = self.proj(x.flatten(0, 1))  # [N·V, 8, 4, 4]
            patch = f.flatten(2).transpose(1, 2).reshape(x.shape[0], 2, 16, 8)
            return patch, patch.mean(2)

    cfg = DiTHeadConfig(token_dim=8, num_tasks=1, width=16, depth=1, heads=2)
    policy = make_bc_policy(
        cfg, action_mean=torch.zeros(7), action_std=torch.ones(7), encoder=MeanPatchEncoder()
    )
    pixels = TensorDict(
        {c: torch.randint(0, 256, (7, 3, 16, 16), dtype=torch.uint8) for c in keys.CAMERAS}, [7]
    )
    calls = []

    def compute():
        calls.append(1)
        return encode_frames(policy.encode_pixels, pixels, batch_size=3, progress=False)

    cache = TokenCache(tmp_path)
    tokens = cache.get_or_compute({"dataset": "toy", "encoder": "x"}, compute, name="toy")
    assert tokens.shape == (7, 34, 8) and calls == [1]
    torch.testing.assert_close(tokens[2:4], policy.encode_pixels({c: pixels[c][2:4] for c in keys.CAMERAS}))
    cache.get_or_compute({"dataset": "toy", "encoder": "x"}, compute, name="toy")
    assert calls == [1]


def test_a_crafted_entry_is_discarded_with_a_warning_and_recomputed_never_unpickled(tmp_path, caplog):
    from crafted import plant_pickled_entry

    cache = TokenCache(tmp_path / "cache")
    calls = []

    def compute():
        calls.append(1)
        return TensorDict({"tokens": torch.arange(12.0).reshape(4, 3)}, [4])

    cache.get_or_compute(_parts(), compute, name="spatial")
    marker = tmp_path / "marker"
    plant_pickled_entry(cache.entry_dir(_parts(), name="spatial") / "data", marker)
    with caplog.at_level("WARNING", logger="tclewm_rl.trainers.token_cache"):
        value = cache.get_or_compute(_parts(), compute, name="spatial")
    assert not marker.exists(), "the crafted cache entry's code ran"
    assert calls == [1, 1] and torch.equal(value["tokens"], compute()["tokens"])  # recomputed
    assert "notes" not in value.keys()
    assert "is refused" in caplog.text and "NonTensorData" in caplog.text
    # a dtype that is not one is unreadable, not getattr(torch, ...)
    cache.get_or_compute(_parts(encoder="t"), CountingCompute(), name="t")
    meta_path = cache.entry_dir(_parts(encoder="t"), name="t") / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "dtype": "load"}))
    assert cache.get(_parts(encoder="t"), name="t") is None


_RACER = r"""
import sys, time
from pathlib import Path
import torch
from tclewm_rl.trainers.token_cache import TokenCache

role, cache_dir, sync = sys.argv[1], sys.argv[2], Path(sys.argv[3])
parts = {"dataset": "/data/spatial", "manifest": "m", "encoder": "wm:" + role}  # one encoder per process
fill = {"A": 1.0, "B": 2.0}[role]


def wait_for(path, timeout):
    t0 = time.monotonic()
    while not path.exists():
        if time.monotonic() - t0 > timeout:
            return False
        time.sleep(0.02)
    return True


class Pausing(TokenCache):
    # Process A pauses right after publishing its entry, before it reads it back: the moment when,
    # without a lock, another process's miss can evict it. B runs its whole miss meanwhile (or
    # cannot, if the entry is protected), and A goes on after B finished or 4 s passed.
    paused = False

    def entries(self, name=None):
        out = super().entries(name)
        if role == "A" and not self.paused and (sync / "a_computed").exists():
            self.paused = True
            (sync / "a_published").touch()
            print("b_finished_during_pause", wait_for(sync / "b_done", 4.0), flush=True)
        return out

    # the two moments the lock orders: A reading its entry back, B publishing its own (both inside it)
    def _read(self, d, key_parts):
        value = super()._read(d, key_parts)
        if role == "A" and self.paused:
            (sync / "a_read_back").touch()
        return value

    def _publish(self, tmp, d):
        super()._publish(tmp, d)
        if role == "B":
            (sync / "b_published").touch()


cache = Pausing(cache_dir)
if role == "B":
    assert wait_for(sync / "a_published", 120)
def compute():
    if role == "A":
        (sync / "a_computed").touch()
    return torch.full((5, 3), fill)
value = cache.get_or_compute(parts, compute, name="spatial-wm")
assert torch.equal(value, torch.full((5, 3), fill)), value
(sync / f"{role.lower()}_done").touch()
if role == "A":  # its tokens stay valid even after B's miss evicted them from the cache folder
    assert wait_for(sync / "b_done", 120)
    assert torch.equal(value, torch.full((5, 3), fill))
    assert not cache.entry_dir(parts, name="spatial-wm").exists()
print("ok", role, flush=True)
"""


def test_two_processes_sharing_a_name_never_evict_an_entry_before_it_is_read_back(tmp_path):
    # The race of two comparisons whose world-model-encoder BC stages share a dataset, hence a cache
    # name: A publishes its tokens; B misses, publishes its own and evicts A's; A reads back nothing
    # ("could not be read back after writing"). With the lock, B's miss waits until A has its tokens.
    import os
    import subprocess
    import sys

    pytest.importorskip("fcntl")
    script, sync = tmp_path / "racer.py", tmp_path / "sync"
    script.write_text(_RACER)
    sync.mkdir()
    env = dict(os.environ, OMP_NUM_THREADS="1")
    procs = {r: subprocess.Popen([sys.executable, str(script), r, str(tmp_path / "cache"), str(sync)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
             for r in ("B", "A")}  # fmt: skip
    out = {r: p.communicate(timeout=300) for r, p in procs.items()}
    for r, p in procs.items():
        assert p.returncode == 0, (r, out[r][1][-3000:])
        assert f"ok {r}" in out[r][0]
    # B could not run its miss while A was between publishing and reading back
    assert "b_finished_during_pause False" in out["A"][0]
    # A read its entry back before B published (and evicted): the order the lock guarantees (a_done and
    # b_done, touched after the lock is released, may come in either order)
    assert (sync / "a_read_back").stat().st_mtime_ns <= (sync / "b_published").stat().st_mtime_ns
    # and the cache ends with B's entry alone (A's was evicted after A had read it)
    assert [d.name.rsplit("-", 1)[0] for d in TokenCache(tmp_path / "cache").entries()] == ["spatial-wm"]
