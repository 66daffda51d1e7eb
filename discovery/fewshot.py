"""Few-shot detection over proposal embeddings: SSOD-Dist and SSOD-Cluster's detector head.

- SSOD-Dist (the paper's): ``k`` labelled boxes per instance are embedded like proposals; a
  proposal takes the label of its nearest labelled embedding, scored ``2.0 - distance`` (unit
  vectors lie at most 2 apart, so the score is positive and falls with distance).
- SSOD-Cluster: whole clusters are named (``oracle_names`` stands in for the person in
  benchmarks); a classifier over the embeddings, with a background class, learns from the named
  clusters' proposals. By default ``NearestExamples`` over every named member and background
  proposal (a query nearest a background example is ranked below every query nearest an
  object's); ``LinearHead`` the parametric alternative: multinomial logistic regression
  (scikit-learn's). Both are plain arrays, so a detector file holds them without pickling.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BACKGROUND = 0  # the class id of "no object" in every head


def draw_examples(
    instance: np.ndarray, shots: list[int], rng: np.random.Generator
) -> dict[int, np.ndarray]:
    """{k: sorted indices of up to ``k`` rows per instance (> 0) of ``instance`` (N,)} for each
    k of ``shots``, nested: one random order of each instance's rows, its first k taken, so
    every k's examples hold the smaller k's. A curve over k then shows what more labelled
    boxes add to the same ones, not another draw's luck at each k."""
    instance = np.asarray(instance)
    orders = [
        rng.permutation(np.flatnonzero(instance == i)) for i in np.unique(instance[instance > 0])
    ]
    return {
        k: np.sort(np.concatenate([o[:k] for o in orders])) if orders else np.zeros(0, np.int64)
        for k in shots
    }


def nearest_example(
    queries: np.ndarray, examples: np.ndarray, example_labels: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(labels (N,), scores (N,)): each query's nearest example's label and ``2 - distance``."""
    from sklearn.neighbors import NearestNeighbors

    if len(examples) == 0 or len(queries) == 0:
        return np.zeros(len(queries), np.int64), np.zeros(len(queries), np.float32)
    index = NearestNeighbors(n_neighbors=1).fit(examples)
    distance, nearest = index.kneighbors(queries)
    labels = np.asarray(example_labels)[nearest[:, 0]]
    return labels.astype(np.int64), (2.0 - distance[:, 0]).astype(np.float32)


@dataclass(frozen=True, eq=False)
class NearestExamples:
    """SSOD-Dist's classifier: ``vectors`` (M, D) labelled embeddings, ``labels`` (M,) ids;
    examples labelled ``BACKGROUND`` (SSOD-Cluster's) stand for "no object"."""

    vectors: np.ndarray
    labels: np.ndarray

    def classify(self, vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(labels (N,), scores (N,)): the nearest object example's label and ``2 - distance``,
        less 2 where a background example lies nearer still (scores then fall in [-2, 0)).

        A query nearer background keeps its object label, ranked below every query nearer an
        object, rather than being dropped: AP reads the ranking, and dropping it costs the
        objects a background example happens to lie near their recall."""
        objects = np.asarray(self.labels) != BACKGROUND
        labels, scores = nearest_example(vectors, self.vectors[objects], self.labels[objects])
        if objects.all() or not objects.any():
            return labels, scores
        _, background = nearest_example(vectors, self.vectors[~objects], self.labels[~objects])
        return labels, np.where(background > scores, scores - 2.0, scores).astype(np.float32)


@dataclass(frozen=True, eq=False)
class LinearHead:
    """Softmax classes over embeddings: ``weight`` (C, D), ``bias`` (C,), ``classes`` (C,) int64
    class ids, ``BACKGROUND`` among them."""

    weight: np.ndarray
    bias: np.ndarray
    classes: np.ndarray

    def probabilities(self, vectors: np.ndarray) -> np.ndarray:
        """(N, C) class probabilities."""
        logits = np.asarray(vectors, np.float64) @ self.weight.T + self.bias
        logits -= logits.max(axis=1, keepdims=True)
        e = np.exp(logits)
        return e / e.sum(axis=1, keepdims=True)

    def classify(self, vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(labels (N,), scores (N,)): each vector's likeliest object class and its probability."""
        p = self.probabilities(vectors)
        objects = self.classes != BACKGROUND
        best = np.argmax(np.where(objects[None, :], p, -1.0), axis=1)
        return self.classes[best], p[np.arange(len(p)), best].astype(np.float32)


def fit_head(vectors: np.ndarray, labels: np.ndarray, seed: int = 0, c: float = 1.0) -> LinearHead:
    """A ``LinearHead`` fitted to ``labels`` (N,) class ids (``BACKGROUND`` for no object), the
    classes weighted to equal shares so a few named objects are not drowned by background."""
    from sklearn.linear_model import LogisticRegression

    classes = np.unique(labels)
    if len(classes) < 2:
        raise ValueError("a head needs at least two classes (an object and background)")
    model = LogisticRegression(C=c, max_iter=2000, class_weight="balanced", random_state=seed)
    model.fit(np.asarray(vectors, np.float64), labels)
    weight, bias = model.coef_, model.intercept_
    if len(classes) == 2:  # scikit-learn keeps one row for two classes: spell out both
        weight = np.vstack([-weight / 2, weight / 2])
        bias = np.array([-bias[0] / 2, bias[0] / 2])
    return LinearHead(weight, bias, model.classes_.astype(np.int64))


def oracle_names(labels: np.ndarray, gt_instance: np.ndarray) -> tuple[dict[int, int], int]:
    """What a person naming clusters would write: ({cluster: instance}, clusters looked at).

    Each instance's dominant cluster (the one holding most of its proposals) is shown once and
    named by its majority member (background included: a cluster mostly of background is
    skipped, though looking at it still costs a label)."""
    labels, gt_instance = np.asarray(labels), np.asarray(gt_instance)
    shown = set()
    for instance in np.unique(gt_instance[gt_instance > 0]):
        clustered = labels[(gt_instance == instance) & (labels >= 0)]
        if len(clustered):
            ids, sizes = np.unique(clustered, return_counts=True)
            shown.add(int(ids[np.argmax(sizes)]))
    names = {}
    for cluster in sorted(shown):
        members = gt_instance[(labels == cluster) & (gt_instance >= 0)]
        ids, sizes = np.unique(members, return_counts=True)
        majority = int(ids[np.argmax(sizes)]) if len(ids) else BACKGROUND
        if majority > 0:
            names[cluster] = majority
    return names, len(shown)
