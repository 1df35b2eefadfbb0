"""`torchrun` on CPU (gloo): 2 ranks give what one process gives, and a killed job resumes.

Most multi-rank runs are forked from this process with torchrun's environment
(RANK, WORLD_SIZE, MASTER_ADDR, ...) and call the CLI's main(), so they skip the
seconds of importing torch again; the killed-rank test runs the real
``python -m torch.distributed.run --standalone --nproc_per_node 2 -m handvis extract``.
"""
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from handvis.training import distributed
from handvis.cli import main
from handvis.training.ddp import RankBatches

from tests.colour_task import write_task

SHARD = "10"          # rows per shard: 48 train rows (24 samples x 2 copies) -> 5 shards, one across the copies


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank_main(rank: int, world: int, port: int, argv: list[str]) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world), LOCAL_WORLD_SIZE=str(world),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    rc = main(argv)
    distributed.cleanup()
    if rc != 0:
        raise RuntimeError(f"rank {rank}: handvis {argv[0]} exited with {rc}")


def run_ranks(*argv, world: int = 2) -> None:
    """``handvis ARGV`` on ``world`` forked ranks, as torchrun would start them."""
    torch.multiprocessing.start_processes(_rank_main, args=(world, free_port(), [str(a) for a in argv]),
                                          nprocs=world, start_method="fork")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    base = tmp_path_factory.mktemp("dist")
    root = base / "hint"
    write_task(root, "TRAIN_gen_img", 24, 0)
    write_task(root, "VAL_gen_img", 20, 1)
    cfg = {
        "name": "dist-test", "out": str(base / "run"), "seeds": [0],
        # No dropout: each rank draws its own masks, the one thing that differs from one process.
        "model": {"backbone": "tiny_cnn", "backbone_kwargs": {"feat_dim": 32}, "hidden_dim": 32, "dropout": 0.0},
        "data": {"kind": "hint", "root": str(root), "train_subsets": ["TRAIN_gen_img"],
                 "val_subsets": ["VAL_gen_img"], "test_subsets": ["VAL_gen_img"],
                 "augment": "hint", "augment_copies": 1, "num_workers": 0},
        "train": {"epochs": 3, "batch_size": 7, "lr": 0.02, "warmup_epochs": 1, "cache_dtype": "float32"},
    }
    config = base / "exp.yaml"
    config.write_text(yaml.safe_dump(cfg))
    # The reference: one process.
    assert main(["extract", str(config), "--quiet", "--shard-size", SHARD, f"train.cache_dir={base / 'cache1'}"]) == 0
    return {"base": base, "root": root, "config": config, "cache1": base / "cache1"}


def cache_files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def assert_same_cache(folder: Path, reference: Path, world_size: int) -> None:
    """Every shard byte for byte; the manifests differ only in the world size they record."""
    got, want = cache_files(folder), cache_files(reference)
    assert sorted(got) == sorted(want)
    assert len([k for k in got if k.endswith(".labels.npz")]) == 2 + 5  # val: 20 rows, train: 48 rows
    for name in got:
        if name.endswith("manifest.json"):
            a, b = json.loads(got[name]), json.loads(want[name])
            assert (a.pop("world_size"), b.pop("world_size")) == (world_size, 1)
            assert a == b and a["complete"]
        else:
            assert got[name] == want[name], name


def test_shard_splits_into_contiguous_blocks_in_rank_order():
    for n in (0, 1, 7, 10):
        for w in (1, 2, 3, 4):
            blocks = [list(distributed.shard(list(range(n)), rank_=r, world=w)) for r in range(w)]
            assert sum(blocks, []) == list(range(n))
            assert max(map(len, blocks)) - min(map(len, blocks)) <= 1
    assert distributed.shard(range(10), rank_=1, world=3) == range(4, 7)
    # Outside torchrun: a world of one.
    assert (distributed.rank(), distributed.world_size(), distributed.shard([3, 1])) == (0, 1, [3, 1])


@pytest.mark.parametrize("drop_last", [True, False])
def test_rank_batches_of_one_process_are_the_shuffling_dataloaders(drop_last):
    def batches(**kwargs):
        return [b.tolist() for b in torch.utils.data.DataLoader(range(23), **kwargs)]

    gen = torch.Generator().manual_seed(5)
    ours = batches(batch_sampler=RankBatches(23, 4, gen, drop_last=drop_last), generator=gen)
    want = batches(batch_size=4, shuffle=True, drop_last=drop_last, generator=torch.Generator().manual_seed(5))
    assert ours == want and len(ours) == (5 if drop_last else 6)


def test_two_ranks_extract_the_cache_of_one_process(world):
    folder = world["base"] / "cache2"
    run_ranks("extract", world["config"], "--quiet", "--shard-size", SHARD, f"train.cache_dir={folder}")
    assert_same_cache(folder, world["cache1"], world_size=2)


def test_a_killed_rank_and_a_restart_give_the_same_cache(world):
    folder = world["base"] / "cache_killed"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HANDVIS_OFFLINE": "1",
           "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1] / "src"), os.environ.get("PYTHONPATH", "")]),
           distributed.FAULT_ENV: "extract:1:1"}  # rank 1 dies (os._exit) after its first train shard
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "handvis", "extract", str(world["config"]), "--quiet", "--shard-size", SHARD,
           "--splits", "train", f"train.cache_dir={folder}"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=150)
    assert proc.returncode != 0, proc.stdout + proc.stderr
    manifest = json.loads((folder / "train" / "manifest.json").read_text())
    assert manifest["complete"] is False
    assert 1 <= len(list((folder / "train").glob("shard_*.labels.npz"))) < 5
    # The job restarted, here on 3 ranks: finished shards are kept, the others computed.
    run_ranks("extract", world["config"], "--quiet", "--shard-size", SHARD, f"train.cache_dir={folder}", world=3)
    assert_same_cache(folder, world["cache1"], world_size=3)


def read_log(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("mode", ["cached", "fine-tune"])
def test_two_rank_training_matches_one_process(world, mode):
    from safetensors.torch import load_file

    base = world["base"]
    extra = ([f"train.cache_dir={world['cache1']}"] if mode == "cached" else
             ["train.cache=false", "model.freeze_backbone=false", "train.epochs=1", "train.warmup_epochs=0"])
    assert main(["train", str(world["config"]), "--quiet", f"out={base / mode / 'one'}", *extra]) == 0
    run_ranks("train", world["config"], "--quiet", f"out={base / mode / 'two'}", *extra)
    one, two = base / mode / "one" / "seed0", base / mode / "two" / "seed0"
    log1, log2 = read_log(one), read_log(two)
    assert [r["world_size"] for r in log1] == [1] * len(log1) and [r["world_size"] for r in log2] == [2] * len(log2)
    # The same global batches (of 7: 4 + 3 samples on the ranks) and the same gradients, summed in
    # another order: equal to float rounding.
    for r1, r2 in zip(log1, log2, strict=True):
        for key in ("train_loss", "val_loss", "val_mAP"):
            assert r2[key] == pytest.approx(r1[key], abs=1e-5), (key, r1, r2)
    w1, w2 = load_file(one / "last" / "model.safetensors"), load_file(two / "last" / "model.safetensors")
    # atol 1e-4: where a gradient is ~0, Adam's normalised step turns the summation order's rounding
    # into up to a few 1e-5 (seen with OMP_NUM_THREADS=1); a wrong loss scale moves every weight by ~lr.
    for k in w1:
        torch.testing.assert_close(w2[k], w1[k], rtol=1e-4, atol=1e-4)
    # One writer: the same files as one process, and no leftovers of a second one.
    assert cache_files(two).keys() == cache_files(one).keys()
    provenance = json.loads((two / "last" / "config.json").read_text())["provenance"]
    assert provenance["world_size"] == 2


def test_training_resumes_with_another_world_size(world):
    base = world["base"] / "resume"
    cache = f"train.cache_dir={world['cache1']}"
    run_ranks("train", world["config"], "--quiet", f"out={base}", cache, "train.epochs=2")   # 2 epochs on 2 ranks
    assert main(["train", str(world["config"]), "--quiet", f"out={base}", cache]) == 0      # the 3rd on one
    reference = world["base"] / "cached" / "one" / "seed0"
    if not reference.exists():
        assert main(["train", str(world["config"]), "--quiet", f"out={reference.parent}", cache]) == 0
    log, ref = read_log(base / "seed0"), read_log(reference)
    assert [r["world_size"] for r in log] == [2, 2, 1]
    for r, r1 in zip(log, ref, strict=True):
        assert r["val_mAP"] == pytest.approx(r1["val_mAP"], abs=1e-5)


def test_two_rank_predict_writes_the_outputs_of_one_process(world, capfd):
    images = world["root"] / "VAL_gen_img"
    inputs = sorted(images.glob("*.jpg"))[:5]
    common = ["--detector", "whole", "--model", "synth", "--keypoints", "none"]
    out1, out2 = world["base"] / "pred1", world["base"] / "pred2"
    assert main(["predict", *map(str, inputs), "--out", str(out1), *common]) == 0
    capfd.readouterr()
    run_ranks("predict", *inputs, "--out", out2, *common)
    printed = capfd.readouterr().out
    got, want = cache_files(out2), cache_files(out1)
    assert sorted(got) == sorted(want) and len(want) == 2 * len(inputs)   # a .png and a .json per image
    assert got == want
    # The merged summary, printed once by rank 0, counts every rank's images.
    summaries = [line for line in printed.splitlines() if line.startswith("handvis predict: ")]
    assert summaries == [f"handvis predict: 5 images, 5 hands; results in {out2}"], printed


# ---------------------------------------------------------------- benchmarks/gpu.sh and its driver

REPO = Path(__file__).resolve().parents[1]
no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="checks what happens without a GPU")


def gpu_recipe():
    import importlib.util

    spec = importlib.util.spec_from_file_location("gpu_recipe", REPO / "benchmarks" / "gpu_recipe.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_gpu_recipe_driver_runs_on_cpu_with_a_tiny_backbone(tmp_path, capsys):
    code = gpu_recipe().main(["--device", "cpu", "--backbone", "tiny_cnn", "--backbone-kwargs", '{"feat_dim": 32}',
                              "--dtype", "fp32", "--crops", "12", "--epochs", "1", "--batch", "4", "--workers", "0",
                              "--peak-tflops", "1", "--work", str(tmp_path)])
    assert code == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # TinyCNN's five stride-2 3x3 convs on a 256x256 crop: 2 * cin * 9 * cout * h * w FLOPs each.
    convs = [(3, 8, 128), (8, 16, 64), (16, 16, 32), (16, 32, 16), (32, 32, 8)]
    assert result["gflop_per_crop"] * 1e9 == sum(2 * a * 9 * b * s * s for a, b, s in convs) == 24_772_608
    assert result["flop_floor_crops_per_s"] == pytest.approx(1e12 / 24_772_608)
    assert (result["cache_rows"], result["head_epochs"]) == (12, 1)
    assert result["recipe_s"] == pytest.approx(result["extract_s"] + result["head_s"])
    assert np.isfinite(result["final_train_loss"])


@no_cuda
def test_gpu_benchmarks_refuse_to_run_without_cuda(capsys):
    assert gpu_recipe().main(["--device", "cuda"]) == 2
    assert "needs a CUDA GPU" in capsys.readouterr().err
    proc = subprocess.run(["bash", str(REPO / "benchmarks" / "gpu.sh")], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHON": sys.executable, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 2 and "gpu.sh: needs a CUDA GPU" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""
