"""Learners on image observations: the encoder (spatial softmax, random shift), batched seeds with convolutions,
learning from pixels what the vector does not hold, frames read from the memory-mapped dataset, checkpoints
that act on frames. The resume cases with images are in test_learn.py's RESUME_CASES."""

import json

import numpy as np
import pytest
import torch

from camera_bags import image_dataset
from oil_nodes.checkpoint import Checkpoint, save_checkpoint
from oil_nodes.learn import bc, bcnd, coil, dwbc
from oil_nodes.learn.data import FlatObservations
from oil_nodes.learn.vision import ConvEncoder, random_shift, spatial_softmax

TINY = {"encoder_channels": (4, 4), "encoder_keypoints": 3, "shift_pad": 2}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return image_dataset(tmp_path_factory.mktemp("images") / "d.oilds")


def test_spatial_softmax_gives_the_peak_position():
    maps = torch.full((2, 1, 5, 9), -30.0)
    maps[0, 0, 1, 7] = 30.0  # row 1 of 5, column 7 of 9
    maps[1, 0, 4, 0] = 30.0
    xy = spatial_softmax(maps)
    torch.testing.assert_close(xy, torch.tensor([[0.75, -0.5], [-1.0, 1.0]]), atol=1e-4, rtol=0)


def test_random_shift_moves_images_and_replicates_edges():
    img = torch.arange(5 * 6, dtype=torch.float32).view(1, 5, 6, 1).repeat(64, 1, 1, 1)
    out = random_shift(img, 2, torch.Generator().manual_seed(0))
    moved = 0
    for o in out:
        # every output is the input shifted by (dy, dx) in [-2, 2], clamped at the edges
        hits = [(dy, dx) for dy in range(-2, 3) for dx in range(-2, 3)
                if torch.equal(o[..., 0], img[0, ..., 0][np.clip(np.arange(5) + dy, 0, 4)][:, np.clip(np.arange(6) + dx, 0, 5)])]
        assert hits
        moved += hits[0] != (0, 0)
    assert moved > 40  # 24 of 25 offsets move the image
    assert torch.equal(random_shift(img, 0, torch.Generator()), img)


def test_frames_are_read_from_the_memory_map_by_index(dataset):
    algo = bc.BC(dataset, {"steps": 1, "hidden": (8,), "batch_size": 4, **TINY})
    obs = algo.data.obs
    assert isinstance(obs, FlatObservations) and isinstance(obs.frames[0], np.memmap)
    assert obs.shape == (len(dataset), 2 + 12 * 12 * 3) and algo.policy.config()["obs_dim"] == obs.shape[1]
    rows = torch.tensor([5, 1, 5])
    flat = obs[rows]
    np.testing.assert_array_equal(flat[:, 2:].numpy().reshape(3, 12, 12, 3), dataset.frames("front")[[5, 1, 5]])
    torch.testing.assert_close(flat[:, :2], algo.data.obs.vector[rows])
    enc = algo.policy.config()["encoder"]
    assert enc == {"vector_dim": 2, "cameras": [{"name": "front", "shape": [12, 12, 3], "channels": "rgb"}],
                   "channels": [4, 4], "keypoints": 3}


@pytest.mark.parametrize("cls,cfg", [
    (bc.BC, {"steps": 6, "hidden": (8,), "batch_size": 8, **TINY}),
    (dwbc.DWBC, {"steps": 6, "d_update_every": 2, "hidden": (8,), "batch_size": 8, **TINY}),
    (bcnd.BCND, {"members": 2, "iterations": 2, "steps_per_iteration": 3, "hidden": (8,), "batch_size": 8, **TINY}),
    (coil.COIL, {"num_trajectories": 1, "loops_per_trajectory": 2, "pretrain_steps": 2, "hidden": (8,),
                 "batch_size": 8, **TINY}),
], ids=["bc", "dwbc", "bcnd", "coil"])
def test_seed_k_of_a_batched_image_run_is_the_single_run(dataset, cls, cfg):
    batched = cls(dataset, cfg, seeds=[3, 1])
    batched.run()
    single = cls(dataset, cfg, seed=1)
    single.run()
    for name in ("policy", "discriminator"):
        a, b = batched.member_module(name, 1), single.member_module(name, 0)
        if a is None:
            continue
        assert any("encoder" in k for k in a.state_dict())
        # The last conv's bias (a constant per keypoint map) cannot move the spatial softmax: its gradient is
        # zero but for rounding, which Adam scales up to steps of lr. Where the batched kernels round otherwise
        # than the single ones (AMD EPYC, AVX-512: gradients 1e-9 apart), that bias alone walks apart.
        last = f"encoder.stacks.0.{len(TINY['encoder_channels'])}.bias"
        for key, v in a.state_dict().items():
            if key != last:  # float tolerance, as test_learn's vector case
                torch.testing.assert_close(v, b.state_dict()[key], rtol=1e-6, atol=1e-7, msg=f"{name}.{key}")
    rows = torch.arange(8)  # ... and the policies still give the same likelihoods
    obs, act = batched.data.obs[rows], batched.data.act[rows]
    a, b = batched.member_module("policy", 1), single.member_module("policy", 0)
    torch.testing.assert_close(a.log_prob(obs, act), b.log_prob(obs, act), rtol=1e-5, atol=1e-5)


def test_bc_learns_from_pixels_what_the_vector_does_not_hold(dataset):
    cfg = {"steps": 300, "hidden": (32,), "batch_size": 32, "variant": "expert", "lr": 3e-3,
           "encoder_channels": (8, 8), "encoder_keypoints": 4, "shift_pad": 1}
    algo = bc.BC(dataset, cfg, seed=0)
    algo.run()
    ck_rows = np.flatnonzero(np.repeat(np.arange(dataset.num_episodes) < 3, 30))  # the expert episodes
    policy = algo.policy.eval()
    with torch.no_grad():
        pred = policy.act(algo.data.obs[torch.as_tensor(ck_rows)]).numpy()
    target = algo.data.act[torch.as_tensor(ck_rows)].numpy()
    error = float(np.mean((pred - target) ** 2))
    # The vector is noise: the best a vector-only policy can do is about the actions' variance.
    assert error < 0.25 * float(np.mean(np.var(target, 0))), (error, float(np.mean(np.var(target, 0))))


def test_checkpoint_acts_on_the_vector_and_the_frames(dataset, tmp_path):
    algo = dwbc.DWBC(dataset, {"steps": 3, "hidden": (8,), "batch_size": 8, **TINY})
    algo.run()
    path = save_checkpoint(tmp_path / "p.ckpt", algo, dataset)
    ck = Checkpoint.load(path)
    assert ck.cameras == ["front"] and ck.meta["policy_config"]["encoder"]["cameras"][0]["shape"] == [12, 12, 3]
    assert ck.meta["discriminator_config"]["encoder"] == ck.meta["policy_config"]["encoder"]
    assert json.loads(json.dumps(ck.meta)) == ck.meta  # all JSON: nothing in it to execute
    vec, frame = np.asarray(dataset.observations[7]), np.asarray(dataset.frames("front")[7])
    a = ck.act(vec, {"front": frame})
    policy = algo.policy.eval()
    with torch.no_grad():
        want = algo.scaler.from_unit(policy.act(algo.data.obs[torch.tensor([7])]).double().numpy())[0]
    np.testing.assert_allclose(a, np.clip(want, -1, 1), rtol=1e-6, atol=1e-6)
    batch = ck.act_batch(np.asarray(dataset.observations[:3]), {"front": np.asarray(dataset.frames("front")[:3])})
    one = ck.act(np.asarray(dataset.observations[2]), {"front": np.asarray(dataset.frames("front")[2])})
    np.testing.assert_allclose(batch[2], one, rtol=1e-5, atol=1e-6)  # float32 batches of 3 and of 1
    with pytest.raises(ValueError, match="no frame from camera 'front'"):
        ck.act(vec)
    with pytest.raises(ValueError, match=r"camera front: frames of shape \(12, 11, 3\)"):
        ck.act(vec, {"front": frame[:, :11]})


def test_encoder_refuses_images_too_small_and_wrong_widths():
    with pytest.raises(ValueError, match="too small"):
        ConvEncoder({"vector_dim": 1, "cameras": [{"name": "x", "shape": [5, 5, 1], "channels": "mono"}],
                     "channels": [4], "keypoints": 2})
    enc = ConvEncoder({"vector_dim": 1, "cameras": [{"name": "x", "shape": [8, 8, 1], "channels": "mono"}],
                       "channels": [4], "keypoints": 2})
    with pytest.raises(ValueError, match="observation of 10 values, the encoder takes 65"):
        enc(torch.zeros(3, 10))


def test_bags_to_a_policy_that_acts_on_preprocessed_messages(tmp_path):
    """Camera bags ingested, trained on with held-out episodes, stopped and resumed through train(); the
    checkpoint acts on frames made from bag messages by camera.preprocess, as policy_server makes them."""
    from types import SimpleNamespace

    from camera_bags import CAMERA_SPEC, frame, write_camera_bag
    from oil_nodes.camera import compressed_fields, preprocess
    from oil_nodes.dataset import Dataset
    from oil_nodes.ingest import ingest
    from oil_nodes.spec import TaskSpec
    from oil_nodes.train import resumable_path, train

    d = TaskSpec.from_yaml(CAMERA_SPEC).to_dict()
    d["observation"][2]["image"].update(height=8, width=12)  # the crop's size: no resize; big enough to encode
    spec = TaskSpec.from_dict(d)
    bags = [write_camera_bag(tmp_path / f"bag{i}", "sqlite3" if i % 2 else "mcap", steps=10 + i) for i in range(3)]
    ingest(bags, spec, tmp_path / "d.oilds")
    config = {"steps": 8, "hidden": (8,), "batch_size": 8, **TINY}
    stop = iter(range(100))
    first = train(tmp_path / "d.oilds", "bc", tmp_path / "p.safetensors", config, holdout=[1],
                  should_stop=lambda: next(stop) >= 3)
    assert not first["finished"]
    done = train(tmp_path / "d.oilds", "bc", tmp_path / "p.safetensors", config, holdout=[1],
                 resume=resumable_path(tmp_path / "p.safetensors"))
    assert done["finished"]
    whole = train(tmp_path / "d.oilds", "bc", tmp_path / "q.safetensors", config, holdout=[1])
    a, b = Checkpoint.load(done["checkpoint"]), Checkpoint.load(whole["checkpoint"])
    for key, v in a.tensors.items():
        assert torch.equal(v, b.tensors[key]), key
    ds = Dataset.load(tmp_path / "d.oilds")
    live = {"front": preprocess(spec.camera("front"), SimpleNamespace(
                height=12, width=16, encoding="rgb8", is_bigendian=0, step=48, data=frame(4).tobytes())),
            "wrist": preprocess(spec.camera("wrist"), SimpleNamespace(**compressed_fields(frame(4), "png")))}
    row = 4  # bag 0's sample that saw frame 4
    np.testing.assert_array_equal(live["front"], ds.frames("front")[row])
    np.testing.assert_array_equal(live["wrist"], ds.frames("wrist")[row])
    np.testing.assert_array_equal(a.act(ds.observations[row], live),
                                  a.act(ds.observations[row], {n: ds.frames(n)[row] for n in live}))
