"""Few-shot detection from a training scan's run to a test scan's: ``fewshot``, ``detect``.

``fewshot(TRAIN_RUN, TEST_RUN)`` scores, on the test scan's annotations, every method the
paper's tables compare, and writes into ``TEST_RUN/fewshot/``:

- ``coco_gt.json``: the test scan's boxes of the evaluated instances (those annotated in both
  scans), COCO ground truth, boxes under the size filter as ``iscrowd`` (ignored);
- ``detections/<method>_k<k>_d<draw>.json`` (and ``ssod_cluster.json``): COCO results;
- ``detector_dist.pt`` (SSOD-Dist's examples at the largest k, draw 0) and
  ``detector_cluster.pt``: detectors ``ssod detect`` applies to new frames;
- ``fewshot_map.png``: mAP over k for each method.

Each draw orders every instance's annotated boxes of the training scan at random once and gives
each k its first k (``draw_examples``): a draw's k = 3 boxes hold its k = 1 box, as few-shot
detection benchmarks nest their shots, so the curve over k compares like with like.
Methods: ``ssod_dist`` (k labelled boxes per instance, nearest labelled embedding, score
2 - distance), ``baseline.untrained`` (the same on the untrained embedder),
``baseline.supervised`` (the same network trained on the k boxes with labels), with
``fewshot.supervised_frcnn`` ``baseline.supervised_frcnn`` (Faster R-CNN fine-tuned on the k
boxes), and ``ssod_cluster`` (named clusters of the training run, its kept and its small ones
(``discovery.small_min_members``): the nearest named member's class,
background members a class; with ``fewshot.cluster_detector: head`` a logistic-regression head
over embeddings, ``prototypes`` the nearest named cluster's mean embedding, or ``frcnn`` Faster
R-CNN fine-tuned on their boxes).
mAP is AP at IoU 0.5 per instance (pycocotools), averaged over instances, then over the draws.
Beside each method's mAP over every evaluated instance, ``ssod_cluster`` and ``ssod_dist`` give
it over the discoverable ones (``map50_discoverable``; ``ssod_cluster.discoverable`` counts
them): those with at least ``discovery.min_members`` proposals in the training scan, the only
ones a kept cluster can hold; naming a small cluster can teach a few more.
"""

from __future__ import annotations

import json
import shutil
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from discovery import coco
from discovery.fewshot import (
    BACKGROUND,
    LinearHead,
    NearestExamples,
    draw_examples,
    fit_head,
    oracle_names,
)
from discovery.supervised import SupervisedSettings, train_supervised
from mapping import imageio
from mapping.annotations import CATEGORIES
from mapping.errors import InputError
from mapping.geometry import box_iou
from mapping.sequence import Sequence
from perception.embedder import Embedder, rebuilt
from perception.frcnn import device_of
from perception.table import EMBEDDINGS, PROPOSALS, ProposalTable
from tools.config import EmbeddingConfig, PerceptionConfig, SsodConfig
from tools.discovery_stage import CLUSTERS, read_clusters, read_embeddings
from tools.figures import png_bytes, pyplot
from tools.frcnn_fewshot import (
    detector_from_record,
    detector_record,
    scan_detections,
    trained_detector,
)
from tools.labelling import LABELS, read_labels
from tools.perception_stage import (
    EMBEDDER,
    embed_table,
    initial_embedder,
    load_embedder,
    model_inputs,
    proposal_source,
    proposal_table,
    save_torch,
)
from tools.runs import merge_metrics, run_sequence, write_config
from tools.seqinfo import open_configured

Progress = Callable[..., None]
FEWSHOT = "fewshot"
SCORED = ("ssod_dist", "baseline", "ssod_cluster")  # the metrics sections fewshot writes
DETECTOR_FORMAT = "ssod-detector-1"


class NoSharedInstanceError(InputError):
    """The two scans annotate no instance in common: there is nothing to score few-shot
    detection on."""


def fewshot(
    train_run: Path,
    test_run: Path,
    config: SsodConfig,
    labels: Path | None = None,
    progress: Progress | None = None,
    unscored_ok: bool = False,
) -> dict:
    """Every few-shot method trained on ``train_run``'s scan and scored on ``test_run``'s.

    Scans that annotate no instance in common raise ``NoSharedInstanceError``; with
    ``unscored_ok`` (``ssod run``, whose later stages need no few-shot figures) it is a warning
    instead, the empty ground truth written and ``fewshot.unscored`` in the metrics saying why."""
    train_run, test_run = Path(train_run), Path(test_run)
    cfg = config.fewshot
    started = time.perf_counter()
    train_seq, test_seq = run_sequence(train_run, config), run_sequence(test_run, config)
    for seq in (train_seq, test_seq):
        if not seq.has_annotations:
            raise InputError(seq.path, "no annotations: few-shot detection is scored on them")
    train_table = ProposalTable.read(train_run / PROPOSALS, len(train_seq))
    test_table = ProposalTable.read(test_run / PROPOSALS, len(test_seq))
    model, saved = load_embedder(train_run / EMBEDDER)
    emb_cfg = EmbeddingConfig.model_validate(saved.get("embedding", {}))
    device = device_of(config.perception.embedding.device)
    write_config(test_run, config)

    labelled = labelled_table(train_seq, train_table)
    kind = labelled.gt_instance  # instance id of an annotated box, 0 for a background proposal
    instances = evaluated_instances(labelled, test_seq)
    gt = coco.ground_truth(coco_images(test_seq), instances)
    out = test_run / FEWSHOT
    if not instances:
        unshared = NoSharedInstanceError(
            test_seq.path, f"no instance is annotated both here and in {train_seq.path}"
        )
        if not unscored_ok:
            raise unshared
        warnings.warn(f"{unshared}: few-shot detection is not scored", stacklevel=2)
        shutil.rmtree(out, ignore_errors=True)  # an earlier run's detections and figures
        out.mkdir()
        imageio.atomic_write_text(out / "coco_gt.json", json.dumps(gt))
        merge_metrics(test_run, drop=SCORED, fewshot={"train_run": str(train_run),
                      "instances": 0, "unscored": unshared.problem})  # fmt: skip
        return {}
    (out / "detections").mkdir(parents=True, exist_ok=True)
    imageio.atomic_write_text(out / "coco_gt.json", json.dumps(gt))

    step = _stepper(progress, 2 + len(cfg.shots))  # the config's ks: sorted, each once
    step("embed")
    untrained = initial_embedder(emb_cfg)
    test_inputs = model_inputs(model, test_seq, test_table, emb_cfg)
    train_inputs = model_inputs(model, train_seq, labelled, emb_cfg)
    vectors = {
        name: (embed_table(m, test_inputs, test_table, device),
               embed_table(m, train_inputs, labelled, device))
        for name, m in (("trained", model), ("untrained", untrained))
    }  # fmt: skip

    def scored(method: str, detections: coco.Detections | tuple[np.ndarray, np.ndarray]) -> dict:
        if isinstance(detections, tuple):  # (labels, scores) of the test scan's proposals
            detections = coco.Detections(test_table.frame, test_table.boxes_xyxy_px, *detections)
        found = coco.results(detections)
        imageio.atomic_write_text(out / "detections" / f"{method}.json", json.dumps(found))
        return coco.ap50_per_category(gt, found, sorted(instances))

    per_draw: dict[str, dict[int, list[dict]]] = {
        "ssod_dist": {},
        "untrained": {},
        "supervised": {},
        "supervised_frcnn": {},
    }
    objects = np.flatnonzero(kind > 0)
    largest = cfg.shots[-1]
    supervised_shots = cfg.shots if cfg.supervised_shots is None else cfg.supervised_shots
    drawn = [draw_examples(kind[objects], cfg.shots, np.random.default_rng([cfg.seed, d]))
             for d in range(cfg.draws)]  # fmt: skip
    for k in cfg.shots:
        step(f"{k}-shot")
        for d in range(cfg.draws):
            ex = objects[drawn[d][k]]
            test_v, train_v = vectors["trained"]
            dist = NearestExamples(train_v[ex], kind[ex])
            per_draw["ssod_dist"].setdefault(k, []).append(
                scored(f"ssod_dist_k{k}_d{d}", dist.classify(test_v))
            )
            if k == largest and d == 0:
                save_detector(out / "detector_dist.pt", model, saved, config, dist, instances,
                              "ssod_dist")  # fmt: skip
            if k in cfg.untrained_shots:
                test_u, train_u = vectors["untrained"]
                plain = NearestExamples(train_u[ex], kind[ex])
                per_draw["untrained"].setdefault(k, []).append(
                    scored(f"untrained_k{k}_d{d}", plain.classify(test_u))
                )
            if cfg.supervised and k in supervised_shots:
                net, head = supervised_detector(labelled, ex, train_inputs, emb_cfg, cfg, k, d,
                                                device)  # fmt: skip
                test_s = embed_table(net, test_inputs, test_table, device)
                per_draw["supervised"].setdefault(k, []).append(
                    scored(f"supervised_k{k}_d{d}", head.classify(test_s))
                )
            if cfg.supervised_frcnn and k in supervised_shots:
                seed = cfg.seed * 1000 + k * 10 + d
                tuned = trained_detector(
                    train_seq, labelled.frame[ex], labelled.boxes_xyxy_px[ex], kind[ex], cfg,
                    seed, device,
                )  # fmt: skip
                per_draw["supervised_frcnn"].setdefault(k, []).append(
                    scored(f"supervised_frcnn_k{k}_d{d}", scan_detections(tuned, test_seq, device))
                )

    step("ssod-cluster")
    cluster = ssod_cluster(train_run, train_seq, train_table, labels, cfg)
    named = cluster["target"] > 0
    if named.any():
        if cfg.cluster_detector == "frcnn":
            classifier = trained_detector(
                train_seq, train_table.frame[named], train_table.boxes_xyxy_px[named],
                cluster["target"][named], cfg, cfg.seed, device,
            )  # fmt: skip
            found = scan_detections(classifier, test_seq, device)
        else:
            classifier = cluster_classifier(train_run, train_table, cluster["target"], cfg)
            found = classifier.classify(vectors["trained"][0])
        cluster["ap"] = scored("ssod_cluster", found)
        save_detector(out / "detector_cluster.pt", model, saved, config, classifier,
                      {**instances, **cluster["extra_names"]},
                      f"ssod_cluster_{cfg.cluster_detector}")  # fmt: skip
    categories = {i: c for i, (_, c) in instances.items()}
    reachable = discoverable(train_table, instances, config.discovery.min_members)
    summary = {
        "ssod_dist": {
            **_summary(per_draw["ssod_dist"], categories),
            "map50_discoverable": _map_by_k(per_draw["ssod_dist"], reachable),
        },
        "baseline": {
            "supervised": _summary(per_draw["supervised"], categories),
            "untrained": _summary(per_draw["untrained"], categories),
            **(
                {"supervised_frcnn": _summary(per_draw["supervised_frcnn"], categories)}
                if cfg.supervised_frcnn
                else {}
            ),
        },
        "ssod_cluster": {
            "map50": coco.mean_ap(cluster["ap"]) if "ap" in cluster else None,
            "per_category": _by_category(cluster["ap"], categories) if "ap" in cluster else {},
            "labels_spent": cluster["spent"],
            "named": cluster["named"],
            "named_small": cluster["named_small"],
            "labels": cluster["source"],
            "training_boxes": int(named.sum()),
            "detector": cfg.cluster_detector,
            "discoverable": len(reachable),
            "map50_discoverable": (
                coco.mean_ap({i: cluster["ap"][i] for i in reachable}) if "ap" in cluster else None
            ),
        },
        "fewshot": {
            "train_run": str(train_run),
            "instances": len(instances),
            "draws": cfg.draws,
            "shots": cfg.shots,
            "seconds": time.perf_counter() - started,
        },
    }
    imageio.atomic_write_bytes(out / "fewshot_map.png", map_plot(summary))
    step("done")
    merge_metrics(test_run, **summary)
    return summary


def labelled_table(seq: Sequence, proposals: ProposalTable) -> ProposalTable:
    """The training scan's annotated boxes over the size filter (``gt_instance`` = their
    instance) and its background proposals (``gt_instance`` 0), in frame order: the boxes a
    labeller could give and the background a detector learns against."""
    rows = []
    for f in range(len(seq)):
        for box in seq.boxes(f):
            if not box.ignored and box.instance_id > 0:
                rows.append((f, box.box_xyxy_px, box.instance_id))
        for i in proposals.ids_of(f)[proposals.gt_instance[proposals.ids_of(f)] == BACKGROUND]:
            rows.append((f, tuple(proposals.boxes_xyxy_px[i]), BACKGROUND))
    names = seq.names
    return ProposalTable(
        frame=np.array([r[0] for r in rows], np.int64),
        name=np.array([names[r[0]] for r in rows], dtype=object),
        boxes_xyxy_px=np.array([r[1] for r in rows], np.float32).reshape(-1, 4),
        score=np.ones(len(rows), np.float32),
        gt_instance=np.array([r[2] for r in rows], np.int64),
        frames=len(seq),
    )


def evaluated_instances(labelled: ProposalTable, test_seq: Sequence) -> dict[int, tuple[str, str]]:
    """(name, category) of each instance with a labelled box in training and one in the test."""
    in_train = set(np.unique(labelled.gt_instance[labelled.gt_instance > 0]).tolist())
    in_test = {
        b.instance_id for f in range(len(test_seq)) for b in test_seq.boxes(f) if not b.ignored
    }
    out = {}
    for i in sorted(in_train & in_test):
        known = test_seq.instances.get(i)
        out[int(i)] = (known.name, known.category) if known else (f"instance_{i}", "other")
    return out


def coco_images(seq: Sequence) -> list[coco.CocoImage]:
    k = seq.intrinsics
    return [
        coco.CocoImage(f, seq.names[f], k.width, k.height, seq.boxes(f)) for f in range(len(seq))
    ]


def supervised_detector(labelled, examples, inputs, emb_cfg, cfg, k: int, draw: int, device):
    """The supervised baseline of one draw: the network from its initialisation trained on the
    drawn boxes and the background proposals of their frames."""
    frames = np.unique(labelled.frame[examples])
    background = np.flatnonzero(
        (labelled.gt_instance == BACKGROUND) & np.isin(labelled.frame, frames)
    )
    rows = np.concatenate([examples, background])
    settings = SupervisedSettings(
        steps=cfg.supervised_steps,
        batch=cfg.supervised_batch,
        lr=cfg.supervised_lr,
        seed=cfg.seed * 1000 + k * 10 + draw,
    )
    net, head, _ = train_supervised(
        initial_embedder(emb_cfg), inputs, rows, labelled.gt_instance[rows], settings, device
    )
    return net, head


def ssod_cluster(run: Path, seq: Sequence, table: ProposalTable, labels: Path | None, cfg) -> dict:
    """SSOD-Cluster's training targets from the run's clusters, its small ones included, and
    their names (``labels.yaml`` from ``ssod label`` when given or present in the run, else the
    oracle on the annotations; ``named_small`` counts the small clusters named): ``target``
    per proposal, the class id of a named cluster's member, ``BACKGROUND`` for a
    proposal overlapping no named one of its frame above ``background_iou``, -1 for the rest."""
    cluster, kept = read_clusters(run / CLUSTERS, len(table))
    path = labels if labels is not None else run / LABELS
    extra: dict[int, tuple[str, str]] = {}
    if labels is not None or path.is_file():
        named, spent, extra = named_from_file(path, seq)
        source = str(path)
    else:
        named, spent = oracle_names(cluster, table.gt_instance)
        source = "oracle"
    target = np.full(len(table), -1, np.int64)
    for c, instance in named.items():
        target[cluster == c] = instance
    small = set(np.unique(cluster[cluster >= kept]).tolist())
    result = {"target": target, "spent": spent, "named": len(named), "source": source,
              "named_small": len(small & set(named)), "extra_names": extra}  # fmt: skip
    positive = target > 0
    near_named = np.zeros(len(table), bool)
    for f in np.unique(table.frame[positive]):
        ids = table.ids_of(f)
        mine = ids[positive[ids]]
        near_named[ids] = box_iou(table.boxes_xyxy_px[ids], table.boxes_xyxy_px[mine]).max(1) > (
            cfg.background_iou
        )
    target[~positive & ~near_named] = BACKGROUND
    return result


def cluster_classifier(
    run: Path, table: ProposalTable, target: np.ndarray, cfg
) -> NearestExamples | LinearHead:
    """SSOD-Cluster's detector over the run's proposal embeddings and ``ssod_cluster``'s
    ``target``, by ``cfg.cluster_detector``:

    - ``members`` (the default): every named member and background proposal an example, a
      proposal taking its nearest named member's class (``NearestExamples``: ranked last where
      a background example lies nearer). Clusters the place split and the fragments' join made
      of several looks are several modes of one class, which no linear boundary follows: on
      fourteen tuning runs 0.336 -> 0.366 mAP against ``head``, 13 of them better (README,
      SSOD-Cluster);
    - ``head``: a logistic-regression classifier on the same examples (background a class);
    - ``prototypes``: each named class's members' mean embedding, made unit length, as its one
      example. No background class: on the tuning worlds background's examples, taking the
      label, took true objects' detections."""
    vectors = read_embeddings(run / EMBEDDINGS, len(table))
    if cfg.cluster_detector == "prototypes":
        classes = np.unique(target[target > 0])
        means = np.stack([vectors[target == c].mean(axis=0) for c in classes])
        means /= np.linalg.norm(means, axis=1, keepdims=True)
        return NearestExamples(means.astype(np.float32), classes.astype(np.int64))
    rows = np.flatnonzero(target >= 0)
    if cfg.cluster_detector == "head":
        return fit_head(vectors[rows], target[rows], cfg.seed, cfg.head_c)
    return NearestExamples(vectors[rows], target[rows])


def named_from_file(path: Path, seq: Sequence) -> tuple[dict[int, int], int, dict]:
    """({cluster: class id}, clusters looked at, {new class id: (name, "other")}) from a
    ``labels.yaml``; names of the sequence's instances take their ids, others new ones."""
    document = read_labels(path)
    by_name = {inst.name: i for i, inst in seq.instances.items()}
    extra: dict[int, tuple[str, str]] = {}
    named = {}
    for cluster, name in document["clusters"].items():
        if name not in by_name:
            new = 100000 + len(extra)
            by_name[name] = new
            extra[new] = (name, "other")
        named[int(cluster)] = by_name[name]
    return named, len(document["clusters"]) + len(document["skipped"]), extra


def _summary(per_draw: dict[int, list[dict]], categories: dict[int, str]) -> dict:
    """Mean over draws of the mAP at each k, and of each category's mean AP."""
    return {
        "map50": _map_by_k(per_draw),
        "per_category": {
            f"k{k}": {c: _mean([_by_category(d, categories).get(c) for d in draws])
                      for c in CATEGORIES}
            for k, draws in sorted(per_draw.items())
        },
    }  # fmt: skip


def discoverable(table: ProposalTable, instances, least: int) -> list[int]:
    """The evaluated ``instances`` a kept cluster of the training scan could hold: those with at
    least ``least`` (discovery.min_members) proposals on them in ``table``, the ones discovery
    can find."""
    ids, counts = np.unique(table.gt_instance[table.gt_instance > 0], return_counts=True)
    many = {int(i) for i, n in zip(ids, counts) if n >= least}
    return sorted(i for i in instances if i in many)


def _map_by_k(per_draw: dict[int, list[dict]], wanted: list[int] | None = None) -> dict:
    """Mean over draws of the mAP (over the ``wanted`` instances only, when given), at each k."""
    return {
        f"k{k}": _mean([coco.mean_ap(d if wanted is None else {i: d[i] for i in wanted})
                        for d in draws])
        for k, draws in sorted(per_draw.items())
    }  # fmt: skip


def _by_category(ap: dict[int, float | None], categories: dict[int, str]) -> dict:
    return {
        c: _mean([v for i, v in ap.items() if categories.get(i) == c and v is not None])
        for c in CATEGORIES
    }


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def _stepper(progress: Progress | None, total: int):
    count = [0]

    def step(note: str) -> None:
        if progress:
            progress("fewshot", min(count[0], total), total, note=note)
        count[0] += 1

    return step


def map_plot(summary: dict) -> bytes:
    """PNG bytes: mAP@0.5 against k for each method, SSOD-Cluster as a line."""
    fig, ax = pyplot().subplots(figsize=(5.5, 4), dpi=100)
    series = (
        ("SSOD-Dist", summary["ssod_dist"]["map50"], "C0"),
        ("supervised", summary["baseline"]["supervised"]["map50"], "C1"),
        ("untrained NN", summary["baseline"]["untrained"]["map50"], "C2"),
    )
    for name, values, colour in series:
        if values:
            ks = sorted(int(k[1:]) for k in values)
            ax.plot(ks, [values[f"k{k}"] for k in ks], "o-", label=name, color=colour)
    cluster = summary["ssod_cluster"]["map50"]
    if cluster is not None:
        ax.axhline(cluster, color="C3", ls="--", label="SSOD-Cluster")
    ax.set_xlabel("labelled boxes per instance (k)")
    ax.set_ylabel("mAP @ IoU 0.5")
    ax.set_ylim(0, 1)
    ax.legend()
    fig.tight_layout()
    return png_bytes(fig)


# ---- detector files and ssod detect ----


def save_detector(path: Path, model: Embedder, saved: dict, config: SsodConfig, classifier,
                  names: dict[int, tuple[str, str]], detector: str) -> None:  # fmt: skip
    """One file holding everything ``ssod detect`` needs: the embedder, its classifier, the
    class names and the proposal settings the embeddings were made with; for a fine-tuned
    Faster R-CNN (``classifier`` from ``trained_detector``) the whole network instead.
    ``detector`` names what made it (``ssod_dist``, ``ssod_cluster_members``, ...): ``method``
    is only the classifier's kind, which several detectors share."""
    import torch

    if hasattr(classifier, "ssod_classes"):
        body = {"method": "frcnn", "frcnn": detector_record(classifier, config.fewshot)}
    elif isinstance(classifier, NearestExamples):
        body = {"method": "dist", "examples": torch.from_numpy(classifier.vectors),
                "example_labels": torch.from_numpy(classifier.labels)}  # fmt: skip
    else:
        body = {"method": "cluster", "weight": torch.from_numpy(classifier.weight),
                "bias": torch.from_numpy(classifier.bias),
                "classes": torch.from_numpy(classifier.classes)}  # fmt: skip
    save_torch(
        {"format": DETECTOR_FORMAT, **body, "detector": detector,
         "embedder": None if body["method"] == "frcnn" else
                     {"kind": model.kind, "config": model.config(), "state": model.state_dict()},
         "embedding": saved.get("embedding", {}),
         "perception": config.perception.model_dump(mode="json"),
         "names": {int(i): list(v) for i, v in names.items()}},
        path,
    )  # fmt: skip


def load_detector(path: Path) -> tuple[Embedder | None, object, dict]:
    """(embedder, classifier, the file's record) of a detector file, or a clear error; a
    fine-tuned Faster R-CNN is its own classifier and has no embedder."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no detector here: `ssod fewshot` writes detector_*.pt")
    try:
        saved = torch.load(path, map_location="cpu", weights_only=False)
        if saved.get("format") != DETECTOR_FORMAT:
            raise KeyError("format")
        model = None
        if saved["method"] != "frcnn":
            e = saved["embedder"]
            model = rebuilt(e["kind"], e["config"])
            model.load_state_dict(e["state"])
        if saved["method"] == "frcnn":
            classifier = detector_from_record(saved["frcnn"])
        elif saved["method"] == "dist":
            classifier = NearestExamples(saved["examples"].numpy(), saved["example_labels"].numpy())
        else:
            classifier = LinearHead(
                saved["weight"].numpy(), saved["bias"].numpy(), saved["classes"].numpy()
            )
    except (KeyError, RuntimeError, TypeError, ValueError, OSError, AttributeError) as err:
        first = next(iter(str(err).splitlines()), type(err).__name__)
        raise InputError(path, f"not a detector written by ssod fewshot ({first})") from None
    return model, classifier, saved


def detect(
    model_path: Path,
    sequence: Path,
    out: Path,
    config: SsodConfig,
    draw: bool = False,
    min_score: float = 0.5,
    progress: Progress | None = None,
) -> dict:
    """A detector file applied to every frame of ``sequence``: ``OUT/detections.json`` (COCO
    results, image ids the frame indices listed in ``OUT/images.json``), with annotations
    ``OUT/coco_gt.json`` and the mAP over the detector's instances, and with ``draw`` the
    frames with their detections scored at least ``min_score`` under ``OUT/frames/``."""
    model, classifier, saved = load_detector(model_path)
    seq = open_configured(Path(sequence), config.reader)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    device = device_of(config.perception.embedding.device)
    if model is None:
        detections = scan_detections(classifier, seq, device, progress)
    else:
        source = proposal_source(PerceptionConfig.model_validate(saved["perception"]))
        table, _ = proposal_table(seq, source, progress)
        emb_cfg = EmbeddingConfig.model_validate(saved["embedding"])
        vectors = embed_table(model, model_inputs(model, seq, table, emb_cfg), table, device)
        detections = coco.Detections(
            table.frame, table.boxes_xyxy_px, *classifier.classify(vectors)
        )
    found = coco.results(detections)
    imageio.atomic_write_text(out / "detections.json", json.dumps(found))
    images = [{"id": i.id, "file_name": i.file_name, "width": i.width, "height": i.height}
              for i in coco_images(seq)]  # fmt: skip
    imageio.atomic_write_text(out / "images.json", json.dumps(images))
    names = {int(i): tuple(v) for i, v in saved["names"].items()}
    result = {"frames": len(seq), "detections": len(found), "method": saved["method"],
              "detector": saved.get("detector", saved["method"]), "map50": None}  # fmt: skip
    if seq.has_annotations:
        gt = coco.ground_truth(coco_images(seq), names)
        imageio.atomic_write_text(out / "coco_gt.json", json.dumps(gt))
        result["map50"] = coco.mean_ap(coco.ap50_per_category(gt, found, sorted(names)))
    if draw:
        draw_detections(seq, detections, names, min_score, out / "frames")
    return result


def draw_detections(
    seq: Sequence, found: coco.Detections, names: dict, min_score: float, folder: Path
) -> None:
    """Each frame as a JPEG with its detections scored at least ``min_score``."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    labels, scores = found.instance, found.score
    for frame in seq:
        f = frame.index
        image = np.ascontiguousarray(frame.rgb[:, :, ::-1])
        for i in np.flatnonzero(found.frame == f):
            if scores[i] < min_score:
                continue
            x0, y0, x1, y1 = (int(round(float(v))) for v in found.boxes_xyxy_px[i])
            colour = tuple(
                int(c) for c in np.random.default_rng(int(labels[i])).integers(60, 255, 3)
            )
            cv2.rectangle(image, (x0, y0), (x1, y1), colour, 2)
            name = names.get(int(labels[i]), (str(labels[i]),))[0]
            cv2.putText(image, f"{name} {scores[i]:.2f}", (x0, max(12, y0 - 4)),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1)  # fmt: skip
        ok, jpg = cv2.imencode(".jpg", image)
        if ok:
            imageio.atomic_write_bytes(folder / f"{seq.names[f]}.jpg", jpg.tobytes())
