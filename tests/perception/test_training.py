import numpy as np
import pytest
import torch

from perception.association import Pairs
from perception.crops import MEAN, STD, CropBank
from perception.embedder import BoxBatch, CnnEmbedder
from perception.sampler import TripletSampler
from perception.table import ProposalTable
from perception.training import Trainer, TrainingSettings, embed_all


def _toy_problem(objects: int = 6, frames: int = 8, size: int = 16):
    """Every frame shows every object once, side by side; an object's crops share its colour
    pattern, and association links each object's boxes in consecutive frames."""
    rng = np.random.default_rng(0)
    patterns = rng.integers(0, 256, (objects, 4, 4, 3), dtype=np.uint8)
    side = size + 4
    rgb, frame, boxes = [], [], []
    for f in range(frames):
        for o in range(objects):
            tile = np.kron(patterns[o], np.ones((side // 4 + 1, side // 4 + 1, 1), np.uint8))
            noise = rng.integers(-20, 21, (side, side, 3))
            rgb.append(np.clip(tile[:side, :side].astype(int) + noise, 0, 255).astype(np.uint8))
            frame.append(f)
            boxes.append([40 * o, 0, 40 * o + 30, 30])
    n = len(frame)
    table = ProposalTable(
        np.array(frame), np.array([""] * n, dtype=object), np.array(boxes, np.float32),
        np.ones(n, np.float32), np.tile(np.arange(1, objects + 1), frames), frames,
    )  # fmt: skip
    a = np.array([f * objects + o for f in range(frames - 1) for o in range(objects)])
    fa = a // objects
    pairs = Pairs(a, a + objects, fa, fa + 1, np.ones(len(a), np.float32))
    frame_pairs = np.array([(f, f + 1) for f in range(frames - 1)])
    bank = CropBank(np.stack(rgb), None, size, 2)
    return table, pairs, frame_pairs, bank


def _trainer(steps=40, seed=0, negatives="same_frame"):
    table, pairs, frame_pairs, bank = _toy_problem()
    sampler = TripletSampler(table, pairs, frame_pairs, frames_per_step=3, min_crops=12)
    torch.manual_seed(seed)
    model = CnnEmbedder(dim=16, width=8)
    settings = TrainingSettings(
        steps=steps, lr=3e-3, decay_every=10, negatives=negatives, seed=seed
    )
    inputs = lambda ids, rng: BoxBatch(crops=bank.batch(ids, rng))  # noqa: E731
    return Trainer(model, sampler, inputs, settings, torch.device("cpu")), inputs, table


def _held_out_loss(trainer: Trainer, inputs, table) -> float:
    vectors = torch.from_numpy(embed_all(trainer.model, inputs, len(table), torch.device("cpu")))
    labels = torch.from_numpy(table.gt_instance)
    same = (labels[:, None] == labels[None, :]).float()
    distance = torch.cdist(vectors, vectors)
    return float(
        (distance * same).sum() / same.sum() - (distance * (1 - same)).sum() / (1 - same).sum()
    )


@pytest.mark.parametrize("negatives", ["same_frame", "in_step"])
def test_training_lowers_the_loss_and_separates_objects(negatives):
    trainer, inputs, table = _trainer(negatives=negatives)
    before = _held_out_loss(trainer, inputs, table)
    losses = [trainer.step() for _ in range(40)]
    assert np.mean(losses[-10:]) < np.mean(losses[:10])
    assert _held_out_loss(trainer, inputs, table) < before
    assert trainer.optimizer.param_groups[0]["lr"] < 3e-3  # decayed at steps 10, 20, 30, 40


def test_embeddings_are_unit_length_128d_by_default():
    model = CnnEmbedder()
    out = model(BoxBatch(crops=torch.rand(5, 3, 64, 64)))
    assert out.shape == (5, 128)
    torch.testing.assert_close(out.norm(dim=1), torch.ones(5))


@pytest.mark.parametrize("negatives", ["same_frame", "in_step"])
def test_resuming_from_a_checkpoint_reaches_the_same_state(tmp_path, negatives):
    straight, _, _ = _trainer(negatives=negatives)
    for _ in range(6):
        straight.step()
    first, _, _ = _trainer(negatives=negatives)
    for _ in range(3):
        first.step()
    torch.save(first.state(), tmp_path / "last.pt")
    resumed, _, _ = _trainer(seed=0, negatives=negatives)
    resumed.load_state(torch.load(tmp_path / "last.pt", weights_only=False))
    for _ in range(3):
        resumed.step()
    assert resumed.step_count == straight.step_count == 6
    assert resumed.losses == straight.losses
    for a, b in zip(resumed.model.state_dict().values(), straight.model.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_in_step_negatives_train_on_every_negative_of_the_step(monkeypatch):
    trainer, _, table = _trainer(negatives="in_step")
    handed = []

    def spy(embeddings, indices_tuple):
        handed.append(indices_tuple)
        return loss(embeddings, indices_tuple=indices_tuple)

    loss = trainer.loss
    monkeypatch.setattr(trainer, "loss", spy)
    crops = trainer.sampler.sample(np.random.default_rng(trainer.settings.seed)).ids
    trainer.step()
    anchor, positive, negative = (x.numpy() for x in handed[0])
    # Six objects a frame, all apart: each (anchor, positive) has every other crop of the
    # anchor's frame among the step's for its negatives, each once.
    frame = table.frame[crops]
    for a, p in set(zip(anchor, positive)):
        mine = negative[(anchor == a) & (positive == p)]
        assert sorted(mine) == sorted(set(mine))
        assert len(mine) == (frame == frame[a]).sum() - 1


def test_an_unknown_negatives_kind_is_refused():
    with pytest.raises(ValueError, match="in_step"):
        TrainingSettings(negatives="instep")


def test_the_miner_option_trains_on_association_labels():
    table, pairs, frame_pairs, bank = _toy_problem()
    sampler = TripletSampler(table, pairs, frame_pairs, frames_per_step=3, min_crops=12)
    inputs = lambda ids, rng: BoxBatch(crops=bank.batch(ids, rng))  # noqa: E731
    settings = TrainingSettings(lr=1e-3, negatives="miner")
    trainer = Trainer(CnnEmbedder(dim=16, width=8), sampler, inputs, settings, torch.device("cpu"))
    assert np.isfinite([trainer.step() for _ in range(3)]).all()


def test_crop_bank_augments_within_its_jitter():
    bank = CropBank(
        np.random.default_rng(0).integers(0, 256, (3, 20, 20, 3), np.uint8), None, 16, 2
    )
    centred = bank.batch(np.array([0, 1, 2]))
    assert centred.shape == (3, 3, 16, 16)
    torch.testing.assert_close(centred, bank.batch(np.array([0, 1, 2])))
    shifted = bank.batch(np.array([0, 1, 2]), np.random.default_rng(1))
    assert shifted.shape == centred.shape and not torch.equal(shifted, centred)


def test_crop_colours_are_kept_without_colour_jitter_and_changed_with_it():
    rgb = np.random.default_rng(0).integers(0, 256, (4, 20, 20, 3), np.uint8)
    ids = np.arange(4)
    plain = CropBank(rgb, None, 16, 2).batch(ids, np.random.default_rng(1))
    # Shifts and flips move pixels but keep each crop's set of values.
    for n in ids:
        window = (rgb[n].astype(np.float32) / 255.0 - MEAN) / STD
        assert np.isin(plain[n].numpy().round(4), window.transpose(2, 0, 1).round(4)).all()
    jittered = CropBank(rgb, None, 16, 2, colour_jitter=0.25).batch(ids, np.random.default_rng(1))
    assert not torch.allclose(jittered, plain)
