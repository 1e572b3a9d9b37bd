"""Training loop: schedule, parameter groups, checkpoints and resume, DDP, the real reading path.

The data are synthetic frames with a known answer: discs whose colour encodes their NOC, written in
the on-disk format and read back through ``FrameDataset``.
"""

import itertools
import socket

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from sufleca.data.dataset import Frame, ObjectAnnotation, write_frame, write_info
from sufleca.errors import ConfigError, InputError
from sufleca.models.base import crop_padded, images_to_tensor, square_crop_box
from sufleca.models.feature_model import FeatureModelConfig, read_model_file
from sufleca.train import (
    NORMAL_QUANT,
    TrainConfig,
    augment_batch,
    build_crop_set,
    concat_crop_sets,
    evaluate_noc,
    load_checkpoint,
    lr_at,
    param_groups,
    train,
)
from sufleca.types import Camera, Transform9D

TINY_MODEL = FeatureModelConfig(input_size=64, dim=8, n_bins=8, hidden=16, noc_hidden=16,
                                cnn_channels=(8, 16, 16, 32), cnn_blocks=(1, 1, 1, 1))


def synthetic_frames(n, size=96, seed=0, symmetry="__SYM_NONE"):
    """Frames with two discs each; a disc's colour is its NOC x 255 (so NOC is learnable)."""
    rng = np.random.default_rng(seed)
    cam = Camera(fx=size, fy=size, cx=size / 2, cy=size / 2, width=size, height=size)
    vv, uu = np.mgrid[0:size, 0:size].astype(np.float32)
    frames = []
    for f in range(n):
        rgb = (rng.random((size, size, 3)) * 60 + 100).astype(np.uint8)
        noc = np.full((size, size, 3), np.nan, np.float32)
        inst = np.zeros((size, size), np.int32)
        objs = []
        for k in range(2):
            r = rng.uniform(0.15, 0.3) * size
            u0, v0 = rng.uniform(r, size - r, 2)
            d = ((uu - u0) ** 2 + (vv - v0) ** 2) / r**2
            m = (d < 1) & (inst == 0)
            N = np.stack([(uu - u0) / (2 * r) + 0.5, (vv - v0) / (2 * r) + 0.5,
                          0.5 + 0.5 * np.sqrt(np.clip(1 - d, 0, 1))], -1)
            noc[m] = N[m]
            inst[m] = k + 1
            rgb[m] = (N[m] * 255).astype(np.uint8)
            objs.append(ObjectAnnotation(k + 1, "table", symmetry, Transform9D.identity(), "m.ply", "m.ply", "m", 1.0))
        frames.append(Frame(frame_id=f"f{f:04d}", rgb=rgb, depth=np.ones((size, size), np.float32),
                            depth_gt=np.ones((size, size), np.float32), masks=inst.copy(), instance_gt=inst,
                            noc=noc, camera=cam, objects=objs, T_world_from_cam=Transform9D.identity(),
                            scene_id="s"))
    return frames


def write_dataset(root, frames):
    for fr in frames:
        write_frame(root, fr)
    write_info(root, {"frame_ids": [fr.frame_id for fr in frames], "split": "test"})
    return root


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    base = tmp_path_factory.mktemp("frames")
    train_root = write_dataset(base / "train", synthetic_frames(24, seed=0))
    val_root = write_dataset(base / "val", synthetic_frames(6, seed=1))
    return str(train_root), str(val_root)


def _cfg(data, **kw):
    base = {"train_data": data[0], "val_data": data[1], "model": TINY_MODEL, "epochs": 4, "batch_size": 8,
            "lr_start": 1e-4, "lr_peak": 1e-2, "lr_end": 1e-4, "warmup_epochs": 0.5, "min_object_pixels": 50,
            "num_threads": 1, "checkpoint_every": 0}
    base.update(kw)
    return TrainConfig(**base)


def test_lr_schedule_points():
    total, warm = 100, 10
    assert lr_at(0, total, warm, lr_start=1e-6, lr_peak=1.1e-4, lr_end=1e-6) == pytest.approx(1e-6)
    assert lr_at(5, total, warm, lr_start=1e-6, lr_peak=1.1e-4, lr_end=1e-6) == pytest.approx(1e-6 + 0.5 * (1.1e-4 - 1e-6))
    assert lr_at(warm, total, warm, lr_start=1e-6, lr_peak=1.1e-4, lr_end=1e-6) == pytest.approx(1.1e-4)
    assert lr_at(total - 1, total, warm, lr_start=1e-6, lr_peak=1.1e-4, lr_end=1e-6) == pytest.approx(1e-6)
    mid = warm + (total - 1 - warm) / 2
    assert lr_at(int(mid), total, warm, lr_start=1e-6, lr_peak=1.1e-4, lr_end=1e-6) < 1.1e-4


def test_param_groups_no_decay_on_bias_and_norm():
    from sufleca.models.feature_model import FeatureModel
    m = FeatureModel(TINY_MODEL, with_noc_head=True)
    decay, no_decay = param_groups(m, 3e-5)
    assert decay["weight_decay"] == 3e-5 and no_decay["weight_decay"] == 0
    names = {id(p): n for n, p in m.named_parameters()}
    nd = {names[id(p)] for p in no_decay["params"]}
    d = {names[id(p)] for p in decay["params"]}
    assert "head.out.bias" in nd and "encoder.stem.1.weight" in nd  # a GroupNorm weight
    assert "head.fuse.0.norm1.weight" in nd and "encoder.stages.0.0.norm1.bias" in nd
    assert "head.out.weight" in d and "encoder.stages.0.0.conv1.weight" in d
    assert all(p.ndim > 1 for p in decay["params"])
    assert len(d) + len(nd) == sum(1 for p in m.parameters() if p.requires_grad)


def test_config_yaml(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("train_data: x\nepochs: 3\nmodel:\n  dim: 16\n  cnn_channels: [8, 8, 16, 16]\n")
    cfg = TrainConfig.from_yaml(p)
    assert cfg.epochs == 3 and cfg.model.dim == 16 and cfg.model.cnn_channels == (8, 8, 16, 16)
    p.write_text("train_data: x\nepochz: 3\n")
    with pytest.raises(ConfigError, match="epochz"):
        TrainConfig.from_yaml(p)
    p.write_text("model:\n  dimm: 3\n")
    with pytest.raises(ConfigError, match="dimm"):
        TrainConfig.from_yaml(p)
    with pytest.raises(ConfigError, match="not found"):
        TrainConfig.from_yaml(tmp_path / "none.yaml")


def test_unjittered_batch_is_the_pipeline_crop():
    frames = synthetic_frames(3, seed=4)
    ctx = build_crop_set(frames, 64, 0.15, context=1.3, min_object_pixels=50, progress=False)
    exact = build_crop_set(frames, 64, 0.15, context=1.0, min_object_pixels=50, progress=False)
    assert ctx.sources == exact.sources
    b = augment_batch(ctx, torch.arange(len(ctx)), input_size=64, loss_size=64, jitter_scale=0.0, jitter_shift=0.0,
                      color_jitter=0.0, generator=torch.Generator().manual_seed(0))
    # the exact crops equal what the pipeline featurises
    fr = frames[0]
    x0, y0, s = square_crop_box(fr.masks == 1, 0.15)
    ref = images_to_tensor(crop_padded(fr.rgb, x0, y0, s), 64)[0]
    assert (exact.rgb[0].float() / 255 - ref).abs().max() < 1 / 255 + 1e-6
    assert (b["images"] - exact.rgb.float() / 255).abs().mean() < 0.03
    both = torch.isfinite(b["noc"]).all(1) & torch.isfinite(exact.noc.float()).all(1)
    agree = (b["noc"] - exact.noc.float()).abs().amax(1)[both]
    assert both.float().mean() > 0.2 and (agree < 0.05).float().mean() > 0.9
    # target local index 0 is the object the crop is about
    assert bool((exact.inst[0] == 0).any())


def test_training_lowers_loss_and_val_error(data, tmp_path):
    res = train(_cfg(data), out_dir=tmp_path, progress=False)
    losses = [h["loss"] for h in res.history]
    vals = [h["val"]["mean"] for h in res.history]
    assert len(res.history) == 4 and res.step % 4 == 0
    assert losses[-1] < losses[0] * 0.95
    assert vals[-1] < vals[0]
    assert (tmp_path / "model.pt").is_file() and (tmp_path / "best_model.pt").is_file()
    assert read_model_file(tmp_path / "best_model.pt")["meta"]["val_noc_error"]["mean"] == pytest.approx(min(vals))


def _state(path):
    return load_checkpoint(path)


def test_checkpoint_round_trip_bit_exact(tmp_path):
    from sufleca.models.feature_model import FeatureModel
    from sufleca.train import save_checkpoint
    torch.manual_seed(0)
    m = FeatureModel(TINY_MODEL, with_noc_head=True)
    opt = torch.optim.AdamW(param_groups(m, 3e-5), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5)
    for _ in range(2):
        opt.zero_grad()
        m(torch.rand(2, 3, 64, 64))["noc_logits"].square().mean().backward()
        opt.step()
        sched.step()
    cfg = TrainConfig(model=TINY_MODEL)
    save_checkpoint(tmp_path / "c.pt", m, opt, scheduler=sched, step=2, cfg=cfg, extra={"history": [{"epoch": 0}]})
    ck = load_checkpoint(tmp_path / "c.pt")
    assert ck["step"] == 2 and ck["extra"]["history"] == [{"epoch": 0}]
    for k, v in m.state_dict().items():
        assert torch.equal(v, ck["model"][k]), k
    st = opt.state_dict()["state"]
    for i, s in st.items():
        for name in ("exp_avg", "exp_avg_sq"):
            assert torch.equal(s[name], ck["optimizer"]["state"][i][name])
    assert ck["scheduler"]["last_epoch"] == 2
    m2 = FeatureModel(TINY_MODEL, with_noc_head=True)
    m2.load_state_dict(ck["model"])
    x = torch.rand(1, 3, 64, 64)
    assert torch.equal(m.eval()(x)["descriptors"], m2.eval()(x)["descriptors"])


def test_resume_from_middle_is_bit_exact(data, tmp_path):
    cfg = _cfg(data, epochs=2, val_data=None)
    straight = train(cfg, out_dir=tmp_path / "a", progress=False)
    spe = straight.step // 2
    # stop after one epoch and a bit: a run whose process dies at step spe + 2
    crashed = _run_until(cfg, spe + 2, tmp_path / "b")
    assert _state(crashed)["step"] == spe + 2
    resumed = train(cfg, resume=crashed, out_dir=tmp_path / "b", progress=False)
    a = _state(straight.checkpoint)
    b = _state(resumed.checkpoint)
    assert a["step"] == b["step"] == straight.step
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    assert a["scheduler"]["last_epoch"] == b["scheduler"]["last_epoch"]
    torch.testing.assert_close(torch.tensor(a["scheduler"]["_last_lr"]), torch.tensor(b["scheduler"]["_last_lr"]))


class _Stop(Exception):
    pass


def _run_until(cfg, step, out):
    """Run the full schedule but abort right after the checkpoint at ``step`` (a simulated crash)."""
    import sufleca.train.loop as T
    orig = T.save_checkpoint

    def save_then_stop(path, model, optimizer, **k):
        orig(path, model, optimizer, **k)
        if k["step"] == step:
            raise _Stop
    T.save_checkpoint = save_then_stop
    try:
        train(cfg.replace(checkpoint_every=step), out_dir=out, progress=False)
    except _Stop:
        pass
    finally:
        T.save_checkpoint = orig
    return out / "checkpoint.pt"


def test_lr_follows_schedule_during_training(data, tmp_path, monkeypatch):
    """The learning rate each optimiser step used: lr_start at step 0, lr_peak at the end of the
    warm-up, lr_end at the last step."""
    used = []
    orig = torch.optim.AdamW.step

    def record(self, *a, **k):
        used.append(self.param_groups[0]["lr"])
        return orig(self, *a, **k)
    monkeypatch.setattr(torch.optim.AdamW, "step", record)
    cfg = _cfg(data, epochs=2, val_data=None)
    res = train(cfg, out_dir=tmp_path, progress=False)
    total = res.step
    warm = round(0.5 * total / 2)
    assert len(used) == total
    assert used[0] == pytest.approx(1e-4)
    assert used[warm] == pytest.approx(1e-2)
    assert used[total - 1] == pytest.approx(1e-4)
    assert all(x < y for x, y in itertools.pairwise(used[:warm + 1]))  # rising warm-up
    assert all(x >= y for x, y in itertools.pairwise(used[warm:]))  # cosine decay
    for s in (1, warm + 1, total - 2):
        assert used[s] == pytest.approx(lr_at(s, total, warm, lr_start=1e-4, lr_peak=1e-2, lr_end=1e-4))
    assert _state(res.checkpoint)["scheduler"]["last_epoch"] == total


def test_evaluate_noc_known_answer():
    """An oracle whose bin logits peak at the colour-encoded NOC scores below the bin half-width."""
    from sufleca.models.feature_model import FeatureModel
    from sufleca.models.noc_head import rotate_noc_about_up

    m_bins = 64
    cfg = TINY_MODEL.replace(n_bins=m_bins)

    class Oracle(FeatureModel):
        rotate = False

        def forward(self, images, with_noc=True):
            n = images.clone()
            if self.rotate:  # predict the target rotated by 180 deg about up
                n = rotate_noc_about_up(n.permute(0, 2, 3, 1), 2)[1].permute(0, 3, 1, 2)
            bins = (n * m_bins).floor().long().clamp(0, m_bins - 1)
            lg = torch.full((n.shape[0], 3, m_bins) + n.shape[-2:], -50.0)
            lg.scatter_(2, bins[:, :, None], 50.0)
            return {"noc_logits": lg.flatten(1, 2)}

    crops = build_crop_set(synthetic_frames(3, seed=7), 64, 0.15, context=1.0, min_object_pixels=50, progress=False)
    oracle = Oracle(cfg, with_noc_head=True)
    r = evaluate_noc(oracle, crops)
    assert r["n_objects"] == len(crops) and r["median"] < 0.5 / m_bins * 3**0.5 + 0.01
    assert r["mean"] < 0.03
    oracle.rotate = True
    assert evaluate_noc(oracle, crops)["mean"] > 0.2  # NONE symmetry: a rotated answer is wrong
    sym = build_crop_set(synthetic_frames(3, seed=7, symmetry="__SYM_ROTATE_UP_2"), 64, 0.15, context=1.0, min_object_pixels=50,
                         progress=False)
    assert evaluate_noc(oracle, sym)["mean"] < 0.03  # ROTATE_UP_2: the rotated answer is right
    untrained = evaluate_noc(FeatureModel(cfg, with_noc_head=True), crops)
    assert untrained["mean"] > 0.1


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_rank_weights(rank, world, port, cfg, crops, out):
    """One DDP rank: train, then save the final weights this rank holds."""
    import torch.distributed as dist
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        res = train(cfg, rank=rank, world_size=world, train_crops=crops, out_dir=out, progress=False)
        torch.save(res.model.state_dict(), f"{out}/rank{rank}.pt")
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_ddp_two_processes_same_weights(tmp_path):
    crops = build_crop_set(synthetic_frames(12, seed=3), 64, 0.15, context=1.3, min_object_pixels=50, progress=False)
    cfg = TrainConfig(model=TINY_MODEL, epochs=1, batch_size=4, lr_peak=3e-3, min_object_pixels=50,
                      num_threads=1, checkpoint_every=0, max_steps=3)
    mp.spawn(_ddp_rank_weights, args=(2, _free_port(), cfg, crops, str(tmp_path)), nprocs=2, join=True)
    a = torch.load(tmp_path / "rank0.pt", weights_only=True)
    b = torch.load(tmp_path / "rank1.pt", weights_only=True)
    from sufleca.models.feature_model import FeatureModel
    torch.manual_seed(0)  # train() seeds with cfg.seed = 0 before building the model
    init = FeatureModel(TINY_MODEL, with_noc_head=True)
    assert set(a) == set(b) and len(a) > 0
    changed = 0
    for k in a:
        assert torch.equal(a[k], b[k]), k
        changed += int(not torch.equal(a[k], init.state_dict()[k]))
    assert changed > 0  # it trained
    assert load_checkpoint(tmp_path / "checkpoint.pt")["step"] == 3


def test_cli_train(data, tmp_path, capsys):
    import json

    import yaml

    from sufleca.cli import main
    cfg = _cfg(data, epochs=1, max_steps=3)
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(cfg.to_dict()))
    assert main(["train", str(p), "--out", str(tmp_path / "run"), "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["step"] == 3 and (tmp_path / "run" / "model.pt").is_file()
    p.write_text("train_data: x\nbogus: 1\n")
    assert main(["train", str(p)]) == 2
    assert "bogus" in capsys.readouterr().err


def test_crop_cache_round_trip(data, tmp_path):
    from sufleca.train import crop_set_from_dataset
    a = crop_set_from_dataset(data[1], 64, 0.15, context=1.2, min_object_pixels=50, cache_dir=tmp_path, progress=False)
    files = list(tmp_path.glob("crops_*.pt"))
    assert len(files) == 1
    b = crop_set_from_dataset(data[1], 64, 0.15, context=1.2, min_object_pixels=50, cache_dir=tmp_path, progress=False)
    assert a.sources == b.sources and a.context == b.context
    for name in ("rgb", "noc", "inst", "sym"):
        assert torch.equal(getattr(a, name).nan_to_num(7) if name == "noc" else getattr(a, name),
                           getattr(b, name).nan_to_num(7) if name == "noc" else getattr(b, name))
    crop_set_from_dataset(data[1], 64, 0.15, context=1.0, min_object_pixels=50, cache_dir=tmp_path, progress=False)
    assert len(list(tmp_path.glob("crops_*.pt"))) == 2  # other settings, other key


@pytest.mark.slow
def test_crop_workers_match_single_process(data):
    from sufleca.train import crop_set_from_dataset
    one = crop_set_from_dataset(data[1], 64, 0.15, context=1.2, min_object_pixels=50, workers=1, progress=False)
    two = crop_set_from_dataset(data[1], 64, 0.15, context=1.2, min_object_pixels=50, workers=2, progress=False)
    assert one.sources == two.sources
    assert torch.equal(one.rgb, two.rgb) and torch.equal(one.inst, two.inst) and torch.equal(one.sym, two.sym)
    assert torch.equal(one.noc.nan_to_num(7), two.noc.nan_to_num(7))


def _same_crops(a, b):
    assert a.sources == b.sources and a.context == b.context
    assert torch.equal(a.rgb, b.rgb) and torch.equal(a.inst, b.inst) and torch.equal(a.sym, b.sym)
    assert torch.equal(a.noc.nan_to_num(7), b.noc.nan_to_num(7))


def test_object_crops_are_chunk_deterministic_cached_and_concatenate(data, tmp_path):
    from sufleca.data.objects import ObjectRenderConfig
    from sufleca.train import OBJECT_CHUNK, concat_crop_sets, crop_set_from_dataset, object_crop_set

    cfg = ObjectRenderConfig(size=64, min_object_pixels=60)
    a = object_crop_set(OBJECT_CHUNK + 3, 0, "train", cfg=cfg, input_size=64, margin=0.15, context=1.2, min_object_pixels=60, cache_dir=tmp_path, progress=False)
    assert len(a) == OBJECT_CHUNK + 3 and a.rgb.shape[1:] == (3, 77, 77)
    # every crop is about its one object (local index 0) with annotated pixels, with the object's symmetry
    assert all(bool((a.inst[i] == 0).any()) for i in range(len(a)))
    assert set(a.sym[:, 0].tolist()) <= {1, 2, 4, 36} and (a.sym[:, 1:] == 1).all()
    # the first chunk does not depend on how many renders follow it
    b = object_crop_set(OBJECT_CHUNK, 0, "train", cfg=cfg, input_size=64, margin=0.15, context=1.2, min_object_pixels=60, progress=False)
    assert torch.equal(a.rgb[:OBJECT_CHUNK], b.rgb) and torch.equal(a.inst[:OBJECT_CHUNK], b.inst)
    assert len(list(tmp_path.glob("objects_*.pt"))) == 1
    _same_crops(a, object_crop_set(OBJECT_CHUNK + 3, 0, "train", cfg=cfg, input_size=64, margin=0.15, context=1.2, min_object_pixels=60, cache_dir=tmp_path,
                                   progress=False))
    rooms = crop_set_from_dataset(data[1], 64, 0.15, context=1.2, min_object_pixels=50, progress=False)
    both = concat_crop_sets(rooms, a)
    assert len(both) == len(rooms) + len(a) and both.sources[len(rooms):] == a.sources
    with pytest.raises(InputError, match="crop sets differ"):
        concat_crop_sets(rooms, object_crop_set(4, 0, "train", cfg=cfg, input_size=64, margin=0.15, context=1.0, min_object_pixels=60, progress=False))


def test_symmetry_curriculum_floor_and_validation(data):
    from sufleca.train import symmetry_floor

    cur = ((0.25, 4), (0.5, 2))
    assert [symmetry_floor(cur, s, 100) for s in (0, 24, 25, 49, 50, 99)] == [4, 4, 2, 2, 1, 1]
    assert symmetry_floor((), 0, 100) == 1
    with pytest.raises(ConfigError, match="symmetry_curriculum"):
        _cfg(data, symmetry_curriculum=((0.5, 2), (0.25, 4)))
    with pytest.raises(ConfigError, match="symmetry_curriculum"):
        _cfg(data, symmetry_curriculum=((1.5, 2),))


def test_curriculum_changes_the_loss_of_asymmetric_objects(data, tmp_path):
    # with a 4-fold floor the NONE-labelled discs get the minimum over quarter turns: a lower loss
    plain = train(_cfg(data, epochs=1, max_steps=3, seed=3), out_dir=tmp_path / "a", progress=False)
    eased = train(_cfg(data, epochs=1, max_steps=3, seed=3, symmetry_curriculum=((1.0, 4),)),
                  out_dir=tmp_path / "b", progress=False)
    assert eased.history[-1]["loss"] < plain.history[-1]["loss"]


@pytest.mark.slow
def test_object_crop_workers_match_single_process():
    from sufleca.data.objects import ObjectRenderConfig
    from sufleca.train import object_crop_set

    cfg = ObjectRenderConfig(size=64, min_object_pixels=60)
    one = object_crop_set(70, 0, "train", cfg=cfg, input_size=64, margin=0.15, context=1.2, min_object_pixels=60, workers=1, progress=False)
    two = object_crop_set(70, 0, "train", cfg=cfg, input_size=64, margin=0.15, context=1.2, min_object_pixels=60, workers=2, progress=False)
    _same_crops(one, two)


def _bumpy(frames):
    """The frames with a depth that bulges towards the camera on each disc (normals vary)."""
    import dataclasses

    out = []
    for fr in frames:
        inst = fr.instance_gt
        depth = np.full(inst.shape, 2.0, np.float32)
        vv, uu = np.mgrid[0:inst.shape[0], 0:inst.shape[1]].astype(np.float32)
        depth -= 0.3 * np.exp(-(((uu - 40) ** 2 + (vv - 50) ** 2) / 300.0)).astype(np.float32)
        out.append(dataclasses.replace(fr, depth=depth, depth_gt=depth))
    return out


def test_rgbn_crops_carry_the_pipelines_normals_and_train(tmp_path):
    from sufleca.models.base import model_inputs
    from sufleca.models.feature_model import FeatureModel

    frames = _bumpy(synthetic_frames(3, seed=4))
    exact = build_crop_set(frames, 64, 0.15, context=1.0, min_object_pixels=50, progress=False, with_normals=True)
    assert exact.normals is not None and exact.normals.shape == (len(exact), 3, 64, 64)
    assert build_crop_set(frames, 64, 0.15, context=1.0, min_object_pixels=50, progress=False).normals is None
    # the cached normals of a pipeline crop are what the model reads for that crop at run time
    model = FeatureModel(TINY_MODEL.replace(inputs="rgbn")).eval()
    fr = frames[0]
    x0, y0, s = square_crop_box(fr.masks == 1, 0.15)
    x = model_inputs(model, crop_padded(fr.rgb, x0, y0, s), crop_padded(fr.depth, x0, y0, s),
                     fr.camera.cropped(x0, y0, s, s))
    cached = exact.normals[0].float() / NORMAL_QUANT
    assert (cached - x[0, 3:]).abs().max() < 1.5 / NORMAL_QUANT
    assert float(x[0, 3:].std(dim=(1, 2)).max()) > 0.05  # the bump makes them vary
    ctx = build_crop_set(frames, 64, 0.15, context=1.3, min_object_pixels=50, progress=False, with_normals=True)
    b = augment_batch(ctx, torch.arange(len(ctx)), input_size=64, loss_size=32, jitter_scale=0.0, jitter_shift=0.0,
                      color_jitter=0.3, generator=torch.Generator().manual_seed(0))
    assert b["images"].shape == (len(ctx), 6, 64, 64)
    # colour jitter leaves the normals alone; unjittered boxes give the pipeline crop's normals
    assert (b["images"][:, 3:] - exact.normals.float() / NORMAL_QUANT).abs().mean() < 0.05
    with pytest.raises(InputError, match="normals"):
        concat_crop_sets(exact, build_crop_set(frames, 64, 0.15, context=1.0, min_object_pixels=50, progress=False))
    with pytest.raises(InputError, match="inputs are 'rgb'"):
        evaluate_noc(FeatureModel(TINY_MODEL, with_noc_head=True), exact)
    # a few steps of rgbn training run and validate
    res = train(TrainConfig(model=TINY_MODEL.replace(inputs="rgbn"), epochs=1, batch_size=2, max_steps=3,
                            min_object_pixels=50, num_threads=1, checkpoint_every=0),
                out_dir=tmp_path / "run", train_crops=ctx, val_crops=exact, progress=False)
    assert res.step == 3 and np.isfinite(res.best_val["mean"])
    assert read_model_file(res.model_path)["config"]["inputs"] == "rgbn"
