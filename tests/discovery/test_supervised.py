"""The supervised few-shot baseline learns its labelled boxes apart from background."""

from __future__ import annotations

import numpy as np
import torch

from discovery.fewshot import BACKGROUND
from discovery.supervised import SupervisedSettings, train_supervised
from perception.crops import CropBank
from perception.embedder import BoxBatch, CnnEmbedder


def test_cross_entropy_training_classifies_the_labelled_colours():
    rng = np.random.default_rng(0)
    colours = {1: (220, 30, 30), 2: (30, 30, 220), BACKGROUND: (120, 120, 120)}
    labels = np.array([1] * 3 + [2] * 3 + [BACKGROUND] * 10)
    rgb = np.zeros((len(labels), 24, 24, 3), np.uint8)
    for i, c in enumerate(labels):
        rgb[i] = np.clip(np.array(colours[int(c)]) + rng.normal(0, 10, (24, 24, 3)), 0, 255)
    bank = CropBank(rgb, None, size=20, jitter=2, colour_jitter=0.1)

    def inputs(ids, generator):
        return BoxBatch(crops=bank.batch(ids, generator))

    torch.manual_seed(0)
    model = CnnEmbedder(dim=16, width=8)
    rows = np.arange(len(labels))
    settings = SupervisedSettings(steps=60, batch=16, lr=3e-3, seed=0)
    net, head, losses = train_supervised(model, inputs, rows, labels, settings, torch.device("cpu"))
    assert np.mean(losses[-10:]) < np.mean(losses[:10])
    with torch.no_grad():
        vectors = net(inputs(rows, None)).numpy()
    predicted, scores = head.classify(vectors)
    objects = labels != BACKGROUND
    assert (predicted[objects] == labels[objects]).all()
    assert scores[objects].min() > scores[~objects].max()
    assert sorted(head.classes.tolist()) == [BACKGROUND, 1, 2]
