"""``flo meta-train DOMAIN``: meta-train a FLO goal classifier (CAML) on a generated dataset.

Each iteration draws a meta-batch of training tasks, augments the images, adapts on each task's K
positives (``train_steps`` inner steps) and takes one Adam step on the initial parameters with the query
loss. Every ``val_every`` iterations it measures few-shot AUC on validation tasks (adapting with
``test_steps``). Training state (parameters, Adam, RNGs, iteration) is saved atomically every
``checkpoint_every`` iterations and when stopped, and a rerun with the same ``out_dir`` resumes from it. At
the end the reward threshold is chosen on validation tasks and the classifier checkpoint is written.

Files in ``out_dir``: ``state.pt`` (resume), ``flo.safetensors`` (the result), ``tb/`` (TensorBoard).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from common.dataset import Dataset
from common.domains.arrange import one_colour
from services.classifier.baselines import FloMetric
from services.classifier.checkpoint import CheckpointError, load_state, save_state, save_tensors
from services.classifier.episodes import Episode, EpisodeSampler, gather
from services.classifier.evaluate import EpisodeScores, pooled_auc, score_episodes, task_aucs
from services.classifier.flo import INNER_LR_PREFIX, FloClassifier
from services.classifier.maml import InnerConfig, MetaBatch, augment, meta_loss, permute_channels
from services.classifier.model import GoalNet, NetConfig, build, params_of, to_input
from services.classifier.pretrain import new_probe, pretrain_features, probe_loss, probe_target
from services.classifier.reward import ThresholdChoice, choose_threshold

log = logging.getLogger(__name__)

STATE_FILE = "state.pt"
CHECKPOINT_FILE = "flo.safetensors"
# Fields that may change between a run and its resumption (they do not change what is being learned).
RESUMABLE_CHANGES = {
    "iterations",
    "meta_lr",
    "lr_drops",
    "lr_drop_factor",
    "val_every",
    "checkpoint_every",
    "log_every",
    "num_threads",
    "until_auc",
    "test_steps",
    "init_from",  # read only when a run starts, never on resume
    "threshold_own_negatives",  # read only when the threshold is chosen, at the end
}


@dataclass(frozen=True)
class MetaTrainConfig:
    """Meta-training settings; defaults follow the authors' code, departures are measured (both in
    docs/design-notes.md, "Goal classifier")."""

    iterations: int = 50_000
    """Meta-iterations (Adam steps on the initial parameters)."""
    meta_batch: int = 8
    """Tasks per meta-iteration."""
    k_shot: int = 5
    """Support positives per task (the inner loop sees only these)."""
    query_positives: int = 5
    """Held-out positives in each task's query set."""
    query_negatives: int | None = None
    """Negatives in each query set, drawn from the task's failures; None = as many as query positives."""
    own_negatives_fraction: float = 0.5
    """Share of each query's negatives drawn from the task's own ``negatives`` (rope: its start and the shapes
    on its way to the goal; navigation: far views of its room; arrangement: all its failures already), the
    rest from all its failures (``EpisodeSampler``). Among a rope task's thousands of failures its start,
    the same rope before the drags, was almost never drawn: with 0 a classifier at test AUC 0.95 fired on
    the start of 77 % of the test tasks. With 0.5 and 10 own negatives a task (rope generator 2), ``flo
    meta-train rope --until-auc 0.95`` stopped at 8,000 iterations (val AUC 0.953) at test AUC 0.930 with
    no test start firing (another seed's dataset: AUC 0.938, none). A state or checkpoint saved before this
    field existed reads as 0.0, what that code did."""
    similar_negatives_fraction: float = 0.0
    """Share of each query's negatives drawn from the positives of look-alike concepts (navigation: kinds of
    the target's colour or shape, ``Dataset.similar_negatives``); 0 for domains that define none. See
    docs/design-notes.md, "Shape, not only colour"."""
    same_colour_task_fraction: float = 0.0
    """Arrangement: share of each meta-batch's tasks whose two objects share a colour, so that only their
    shapes tell them apart (112 of data/arrange-big's 880 training tasks, drawn that often at 0). See
    docs/design-notes.md, "Pairs of one colour, and look-alikes"."""
    feature_pretrain_iterations: int = 0
    """Adam steps that first train the conv layers on ``feature_pretrain_target``
    (``services.classifier.pretrain``), in a fresh run only, after ``init_from``; 0 = none."""
    feature_pretrain_target: str = "concept"
    """What that pretraining teaches: 'concept' (name each positive's concept) or 'position' (arrangement:
    where the object of each colour and of each shape stands), 'shape' (arrangement: where each shape
    stands, with the images' RGB channels in a random order) or 'shape+colour' (both: the shapes from the
    permuted images, the colours from the images as they are)."""
    feature_aux_weight: float = 0.0
    """Weight of ``feature_pretrain_target``'s loss, on a batch of its own images, added to every
    meta-iteration's query loss, so that meta-training keeps what pretraining taught the conv layers; its
    linear layer is pretraining's (a fresh one without pretraining), trained on and saved in the state. 0 =
    none. See docs/design-notes.md, "Keeping the shapes through meta-training"."""
    inner_lr: float = 0.2
    """Inner step size on the loss reduced by ``inner_reduction`` (see ``InnerConfig.lr``)."""
    inner_reduction: str = "mean"
    """'mean' or 'sum' (authors, with step size 1.0) of the inner cross-entropy over the K positives."""
    inner_clip: float = 80.0
    """Element-wise clamp of inner gradients; 0 = none."""
    train_steps: int = 1
    """Inner gradient steps during meta-training."""
    test_steps: int = 1
    """Inner gradient steps at validation and test time (stored in the checkpoint). The authors take more at
    test than in training (10 vs 1); here that lost AUC: a rope net meta-trained with 1 step scored val AUC
    0.93 adapted with 1 step, 0.67 with 2 and 0.78 with 10 (navigation test tasks: 0.97 vs 0.95-0.96), and
    half or twice the step size lost too, so the default adapts exactly as meta-training did."""
    first_order: bool = False
    """Drop second-order terms (treat inner gradients as constants)."""
    learn_inner_lr: bool = False
    """Meta-SGD: a step size per parameter element, starting at ``inner_lr`` and meta-learned with the
    parameters by the same Adam; stored in the checkpoint beside them."""
    init_from: str | None = None
    """A FLO checkpoint (same network) whose parameters, and learned step sizes if it has them, start this run
    instead of a random initialisation; read once, when the run starts."""
    meta_lr: float = 1e-3
    """Adam learning rate on the initial parameters (before any ``lr_drops``)."""
    lr_drops: tuple[int, ...] = ()
    """Iterations at which the Adam rate is multiplied by ``lr_drop_factor``. The arrangement net sat at val
    AUC 0.84 from 4,500 to 7,225 iterations at 1e-3; resumed there at 3e-4 it reached 0.866 by 12,000. The rate
    is set from this schedule every iteration, so the schedule may change on resume."""
    lr_drop_factor: float = 0.3
    """Factor applied at each of ``lr_drops``."""
    brightness: tuple[float, float] = (0.5, 1.5)
    """Range of the per-image brightness factor (augmentation); equal ends disable it."""
    translate: int = 8
    """Maximum random translation in pixels (augmentation); 0 disables it."""
    permute_colours: bool = False
    """Augmentation: each task of a meta-batch sees its support and query images with one random order of
    the RGB channels, the same for all its images, so that a task's objects keep their colours within it
    but a shape meets colours it never has in the data (docs/design-notes.md, "Pairs of one colour, and
    look-alikes")."""
    net: NetConfig | None = None
    """Architecture; None = Appendix A's net for the dataset's domain."""
    vgg_path: str | None = None
    """Local VGG-16 weights (.safetensors/.npz) to initialise the first conv from; None = random."""
    use_vmap: bool = True
    """Batch the tasks of a meta-batch with ``vmap`` (else a Python loop; same result)."""
    seed: int = 0
    """Seed of initialisation, task sampling and augmentation."""
    val_every: int = 500
    """Iterations between validations (few-shot AUC on val tasks); 0 = only at the end."""
    val_episodes: int = 1
    """Episodes per validation task."""
    checkpoint_every: int = 500
    """Iterations between saves of the resumable training state."""
    log_every: int = 50
    """Iterations between TensorBoard scalars."""
    threshold_criterion: str = "balanced_accuracy"
    """What the reward threshold maximises on validation tasks ('balanced_accuracy' or 'f1')."""
    threshold_episodes: int = 3
    """Episodes per validation task used to choose the threshold."""
    threshold_own_negatives: float = 0.0
    """Share of the threshold episodes' negatives drawn from each validation task's own negatives (rope: its
    start, path, twisted, near and edge shapes). With 0 they are drawn from all its failures, nearly all
    other tasks' images, which every threshold over a wide range separates: the choice then lands anywhere
    in that range and moves from one checkpoint to the next (``flo mine`` sets it; docs/design-notes.md)."""
    num_threads: int = 1
    """torch intra-op threads (the machines are shared)."""
    until_auc: float | None = None
    """Finish early (threshold, checkpoint) at the first validation whose mean task AUC reaches this."""

    def lr_at(self, iteration: int) -> float:
        """The Adam rate for the step that follows ``iteration`` completed steps."""
        return self.meta_lr * self.lr_drop_factor ** sum(iteration >= d for d in self.lr_drops)

    @property
    def inner(self) -> InnerConfig:
        return InnerConfig(lr=self.inner_lr, reduction=self.inner_reduction, clip=self.inner_clip)

    def to_json(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> MetaTrainConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(doc) - known
        if unknown:
            raise ValueError(f"unknown meta-train config fields {sorted(unknown)}")
        doc = dict(doc)
        doc.setdefault("own_negatives_fraction", 0.0)  # saved before the field existed: none were drawn
        doc.setdefault("similar_negatives_fraction", 0.0)
        doc.setdefault("same_colour_task_fraction", 0.0)
        doc.setdefault("permute_colours", False)
        doc.setdefault("feature_pretrain_iterations", 0)
        doc.setdefault("feature_pretrain_target", "concept")
        doc.setdefault("feature_aux_weight", 0.0)
        if doc.get("net") is not None:
            doc["net"] = NetConfig.from_json(doc["net"])
        for name in ("brightness", "lr_drops"):
            if name in doc:
                doc[name] = tuple(doc[name])
        return cls(**doc)


@dataclass
class MetaTrainResult:
    iteration: int
    """Iterations done in total (across resumptions)."""
    completed: bool
    """False when stopped early; the state file then resumes the run."""
    checkpoint: Path | None
    """The classifier checkpoint (only when completed)."""
    val_auc: float | None = None
    """Last validation mean per-task AUC."""
    threshold: float | None = None
    history: list[dict[str, float]] = field(default_factory=list)
    """Validation records of this call: iteration, val_auc, val_pooled_auc, elapsed_s (since this call
    started, validation time included)."""


def validate(
    net: GoalNet,
    params: dict[str, torch.Tensor],
    ds: Dataset,
    sampler: EpisodeSampler,
    config: MetaTrainConfig,
    episodes: int,
    seed: int,
    lrs: dict[str, torch.Tensor] | None = None,
) -> EpisodeScores:
    """Few-shot scores on ``sampler``'s tasks with fixed episodes (same ``seed`` = same episodes)."""
    clf = _frozen(net, params, config, lrs)
    return _scores(clf, ds, sampler.eval_episodes(np.random.default_rng([config.seed, seed]), episodes))


def reward_threshold(clf: FloClassifier, ds: Dataset, config: MetaTrainConfig) -> ThresholdChoice:
    """The threshold meta-training stores in ``clf``'s checkpoint: chosen on ``threshold_episodes`` fixed
    episodes per validation task, ``threshold_own_negatives`` of their negatives each task's own."""
    val = EpisodeSampler(ds, ds.tasks("val"), config.k_shot)
    rng = np.random.default_rng([config.seed, 2])
    v = _scores(clf, ds, val.eval_episodes(rng, config.threshold_episodes, config.threshold_own_negatives))
    return choose_threshold(v.scores, v.labels, config.threshold_criterion, seed=config.seed)


def _frozen(
    net: GoalNet,
    params: dict[str, torch.Tensor],
    config: MetaTrainConfig,
    lrs: dict[str, torch.Tensor] | None,
) -> FloClassifier:
    return FloClassifier(
        net,
        {k: v.detach() for k, v in params.items()},
        config.inner,
        config.test_steps,
        lrs={k: v.detach() for k, v in lrs.items()} if lrs is not None else None,
    )


def _scores(clf: FloClassifier, ds: Dataset, episodes: list[Episode]) -> EpisodeScores:
    metric = FloMetric(clf)
    return score_episodes(lambda _t: metric, ds.images, episodes, {})


def _check_resume(saved: dict[str, Any], config: MetaTrainConfig, ds: Dataset, net_cfg: NetConfig) -> None:
    try:
        saved_net = NetConfig.from_json(json.loads(saved["net"])) if "net" in saved else None
    except (TypeError, ValueError):  # fields this code does not know
        saved_net = None
    if saved_net != net_cfg:
        raise CheckpointError(
            f"state was trained with network {saved.get('net', '(unrecorded)')}, this code builds "
            f"{json.dumps(asdict(net_cfg))}; use another out_dir"
        )
    if saved["dataset_version"] != ds.version:
        raise CheckpointError(
            f"state was trained on dataset {saved['dataset_version']}, this is {ds.version}"
        )
    old = MetaTrainConfig.from_json(json.loads(saved["config"]))
    diff = [f.name for f in fields(config) if getattr(old, f.name) != getattr(config, f.name)]
    bad = [d for d in diff if d not in RESUMABLE_CHANGES]
    if bad:
        changes = ", ".join(f"{d} (state {getattr(old, d)!r}, now {getattr(config, d)!r})" for d in bad)
        raise CheckpointError(
            f"cannot resume with changed settings: {changes}; give the state's values or use another out_dir"
        )


def _copy_into(targets: dict[str, torch.Tensor], values: dict[str, torch.Tensor]) -> None:
    """Overwrite each of ``targets`` (trainable leaves) in place with the same-named tensor of ``values``."""
    with torch.no_grad():
        for k, t in targets.items():
            t.copy_(values[k])


HEAD_FIELDS = ("fc", "fc_norm", "presence", "peaks", "pairs", "pairs_pool", "window")
"""NetConfig fields that shape only what follows the conv layers."""


def _widen(t: torch.Tensor, width: int, fill: torch.Tensor) -> torch.Tensor:
    """A [out, in] tensor to [out, width], each row's new columns ``fill`` ([out, 1])."""
    return torch.cat([t, fill.expand(t.shape[0], width - t.shape[1])], dim=1)


def _init_from(
    path: str | Path,
    net: GoalNet,
    net_cfg: NetConfig,
    inner: InnerConfig,
    lrs: dict[str, torch.Tensor] | None,
) -> None:
    """Start from a checkpoint's parameters (and step sizes, when both it and this run have them).

    A checkpoint whose net differs from this run's in its head alone (``HEAD_FIELDS``) gives what fits:
    every tensor of the same name and shape, and a first head layer that this run widened (with pairs)
    takes the checkpoint's columns and zeros in the new ones, so the net starts as the checkpoint's and
    the new features enter as meta-training gives them weight. The rest starts from its random init."""
    clf = FloClassifier.from_checkpoint(path)
    theirs, ours = asdict(clf.net.config), asdict(net_cfg)
    head_differs = [k for k in HEAD_FIELDS if theirs[k] != ours[k]]
    for k in head_differs:
        theirs[k] = ours[k]
    if theirs != ours:
        raise CheckpointError(
            f"{path} holds network {json.dumps(asdict(clf.net.config))}, this run builds {json.dumps(ours)}"
        )
    values, rates = dict(clf.params), clf.lrs
    targets: dict[str, torch.Tensor] = dict(net.named_parameters())
    if head_differs:
        fitting = {}
        for k, t in targets.items():
            v = values.get(k)
            if v is not None and v.shape == t.shape:
                fitting[k] = v
            elif v is not None and v.dim() == 2 and v.shape[0] == t.shape[0] and v.shape[1] < t.shape[1]:
                fitting[k] = _widen(v, t.shape[1], v.new_zeros(t.shape[0], 1))
        log.warning(
            "%s has another head (%s): %d of %d tensors taken, the rest at their init",
            path,
            ", ".join(head_differs),
            len(fitting),
            len(targets),
        )
        targets, values = {k: targets[k] for k in fitting}, fitting
        if lrs is not None and rates is not None:
            # a widened layer's new columns adapt at the mean rate its old ones learned
            rates = {
                k: r if r.shape == lrs[k].shape else _widen(r, lrs[k].shape[1], r.mean(dim=1, keepdim=True))
                for k, r in rates.items()
                if k in targets
            }
            lrs = {k: lrs[k] for k in rates}
    if rates is not None and lrs is None:
        log.warning("%s has learned step sizes; this run adapts with the scalar inner rate instead", path)
    if clf.inner != inner:
        log.warning("%s was meta-trained with inner loop %s, this run uses %s", path, clf.inner, inner)
    _copy_into(targets, values)
    if lrs is not None and rates is not None:
        _copy_into(lrs, rates)
    log.info("initialised from %s (iteration %s)", path, clf.meta.get("iteration"))


def same_colour_tasks(ds: Dataset, fraction: float = 1.0) -> list[str]:
    """Ids of the training tasks whose two objects share a colour, to be ``fraction`` of each meta-batch
    (``same_colour_task_fraction``)."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"same_colour_task_fraction must be in (0, 1], got {fraction}")
    if ds.domain != "arrange":
        raise ValueError(f"same_colour_task_fraction is for arrangement data; {ds.path} is {ds.domain}")
    tasks = ds.tasks("train")
    unpaired = [t.task_id for t in tasks if not (t.goal and "a" in t.goal and "b" in t.goal)]
    if unpaired:
        raise ValueError(
            f"same_colour_task_fraction needs each training goal's objects a and b; {unpaired[0]} has none"
        )
    found = [t.task_id for t in tasks if one_colour(t.goal)]
    if not found:
        raise ValueError(
            f"same_colour_task_fraction is set but no training task of {ds.path} has a pair of one colour"
        )
    return found


def meta_train(
    dataset_dir: str | Path,
    out_dir: str | Path,
    config: MetaTrainConfig = MetaTrainConfig(),
    stop_event: threading.Event | None = None,
    progress: bool = True,
) -> MetaTrainResult:
    """Meta-train (or resume) into ``out_dir``; see the module docstring."""
    torch.set_num_threads(config.num_threads)
    if not 0.0 <= config.threshold_own_negatives <= 1.0:  # before training, not after it
        raise ValueError(f"threshold_own_negatives must be in [0, 1], got {config.threshold_own_negatives}")
    ds = Dataset.open(dataset_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    train = EpisodeSampler(
        ds,
        ds.tasks("train"),
        config.k_shot,
        config.own_negatives_fraction,
        config.similar_negatives_fraction,
        focus=same_colour_tasks(ds, config.same_colour_task_fraction)
        if config.same_colour_task_fraction
        else (),
        focus_fraction=config.same_colour_task_fraction,
    )
    val = EpisodeSampler(ds, ds.tasks("val"), config.k_shot)
    if train.skipped or val.skipped:
        log.warning("skipping %d train / %d val tasks with <= K positives", train.skipped, val.skipped)
    net_cfg = config.net or NetConfig.for_domain(ds.domain)
    net_cfg = replace(net_cfg, image_size=int(ds.images.shape[1]))
    net = build(net_cfg, seed=config.seed, vgg_path=config.vgg_path)
    lrs: dict[str, torch.Tensor] | None = None
    if config.learn_inner_lr:
        lrs = {k: torch.full_like(p, config.inner_lr, requires_grad=True) for k, p in net.named_parameters()}
    if config.feature_aux_weight < 0:
        raise ValueError(f"feature_aux_weight must be >= 0, got {config.feature_aux_weight}")
    aux = (
        probe_target(ds, config.feature_pretrain_target, config.translate)
        if config.feature_aux_weight
        else None
    )
    probe: torch.nn.Linear | None = None
    if aux is not None:
        with torch.random.fork_rng():
            torch.manual_seed(config.seed + 2)
            probe = new_probe(net, aux)
    opt = torch.optim.Adam(
        [*net.parameters(), *(lrs or {}).values(), *(probe.parameters() if probe else ())], lr=config.meta_lr
    )
    rng = np.random.default_rng(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    # the auxiliary batches have their own streams, so that meta-training draws what it would without them
    aux_rng = np.random.default_rng(config.seed + 2)
    aux_gen = torch.Generator().manual_seed(config.seed + 2)
    start = 0
    state_path = out / STATE_FILE
    if state_path.exists():
        saved = load_state(state_path)
        _check_resume(saved, config, ds, net_cfg)
        net.load_state_dict(saved["params"])
        if lrs is not None:
            _copy_into(lrs, saved["inner_lrs"])
        opt.load_state_dict(saved["optimizer"])
        rng.bit_generator.state = json.loads(saved["numpy_rng"])
        gen.set_state(saved["torch_rng"])
        if probe is not None:
            probe.load_state_dict(saved["aux_probe"])
            aux_rng.bit_generator.state = json.loads(saved["aux_numpy_rng"])
            aux_gen.set_state(saved["aux_torch_rng"])
        start = int(saved["iteration"])
        log.info("resuming %s at iteration %d", out, start)
    else:
        if config.init_from is not None:
            _init_from(config.init_from, net, net_cfg, config.inner, lrs)
        if config.feature_pretrain_iterations:
            # its own random streams, so that meta-training draws what it would have without it
            pretrain_features(
                net,
                ds,
                config.feature_pretrain_iterations,
                config.seed + 1,
                config.brightness,
                config.translate,
                progress,
                config.feature_pretrain_target,
                probe,
            )

    def save(iteration: int) -> None:
        save_state(
            state_path,
            {
                "iteration": iteration,
                "params": net.state_dict(),
                "optimizer": opt.state_dict(),
                "numpy_rng": json.dumps(rng.bit_generator.state),
                "torch_rng": gen.get_state(),
                "config": json.dumps(config.to_json()),
                "dataset_version": ds.version,
                "net": json.dumps(asdict(net_cfg)),
                **({"inner_lrs": {k: v.detach() for k, v in lrs.items()}} if lrs is not None else {}),
                **(
                    {
                        "aux_probe": probe.state_dict(),
                        "aux_numpy_rng": json.dumps(aux_rng.bit_generator.state),
                        "aux_torch_rng": aux_gen.get_state(),
                    }
                    if probe is not None
                    else {}
                ),
            },
        )

    n_query_neg = config.query_negatives if config.query_negatives is not None else config.query_positives
    inner = config.inner
    writer = SummaryWriter(str(out / "tb"), purge_step=start)
    result = MetaTrainResult(iteration=start, completed=False, checkpoint=None)
    bar = tqdm(total=config.iterations, initial=start, desc=f"meta-train {ds.domain}", disable=not progress)
    it = start
    started = time.perf_counter()
    reached = False
    try:
        while it < config.iterations and not reached:
            if stop_event is not None and stop_event.is_set():
                break
            t0 = time.perf_counter()
            eps = train.meta_batch(config.meta_batch, config.query_positives, n_query_neg, rng)
            support = np.stack([e.support for e in eps])
            query = np.stack([e.query for e in eps])
            t, k, q = len(eps), support.shape[1], query.shape[1]
            x = to_input(
                gather(ds.images, np.concatenate([support, query], axis=1)).reshape(-1, *ds.images.shape[1:])
            )
            x = augment(x, gen, config.brightness, config.translate).reshape(t, k + q, *x.shape[1:])
            if config.permute_colours:
                x = permute_channels(x, gen)
            batch = MetaBatch(x[:, :k], x[:, k:], torch.from_numpy(np.stack([e.labels for e in eps])))
            loss, acc = meta_loss(
                net,
                params_of(net),
                batch,
                config.train_steps,
                inner,
                config.first_order,
                config.use_vmap,
                lrs,
            )
            aux_loss, aux_metric = (
                probe_loss(net, ds, aux, probe, aux_rng, aux_gen, config.brightness)
                if aux is not None and probe is not None
                else (None, 0.0)
            )
            opt.zero_grad(set_to_none=True)
            (loss if aux_loss is None else loss + config.feature_aux_weight * aux_loss).backward()
            for group in opt.param_groups:
                group["lr"] = config.lr_at(it)
            opt.step()
            it += 1
            bar.update(1)
            if it % config.log_every == 0 or it == start + 1:
                writer.add_scalar("train/query_loss", loss.item(), it)
                writer.add_scalar("train/query_accuracy", acc.item(), it)
                writer.add_scalar("train/seconds_per_iteration", time.perf_counter() - t0, it)
                if aux is not None:
                    writer.add_scalar(f"train/feature_aux_{aux.metric}", aux_metric, it)
                bar.set_postfix(loss=f"{loss.item():.3f}", acc=f"{acc.item():.2f}")
            if config.val_every and it % config.val_every == 0:
                _record_val(net, ds, val, config, it, writer, result, bar, started, lrs)
                reached = config.until_auc is not None and (result.val_auc or 0.0) >= config.until_auc
            if config.checkpoint_every and it % config.checkpoint_every == 0:
                save(it)
        result.iteration = it
        save(it)
        if it < config.iterations and not reached:
            return result
        if not result.history or result.history[-1]["iteration"] != it:
            _record_val(net, ds, val, config, it, writer, result, bar, started, lrs)
        choice = reward_threshold(_frozen(net, params_of(net), config, lrs), ds, config)
        writer.add_scalar("val/threshold", choice.threshold, it)
        writer.add_scalar(f"val/{choice.criterion}_cv", choice.cv_score, it)
        meta = {
            "domain": ds.domain,
            "dataset_version": ds.version,
            "net": asdict(net_cfg),
            "inner": asdict(inner),
            "test_steps": config.test_steps,
            "threshold": choice.threshold,
            "threshold_criterion": choice.criterion,
            "threshold_own_negatives": config.threshold_own_negatives,
            "threshold_cv_score": choice.cv_score,
            "iteration": it,
            "val_auc": result.val_auc,
            "train": config.to_json(),
        }
        tensors = {**params_of(net), **{INNER_LR_PREFIX + k: v for k, v in (lrs or {}).items()}}
        result.checkpoint = save_tensors(out / CHECKPOINT_FILE, tensors, meta)
        result.threshold = choice.threshold
        result.completed = True
        return result
    finally:
        bar.close()
        writer.close()


def _record_val(
    net: GoalNet,
    ds: Dataset,
    val: EpisodeSampler,
    config: MetaTrainConfig,
    it: int,
    writer: SummaryWriter,
    result: MetaTrainResult,
    bar: tqdm,
    started: float,
    lrs: dict[str, torch.Tensor] | None,
) -> None:
    v = validate(net, params_of(net), ds, val, config, config.val_episodes, seed=1, lrs=lrs)
    if lrs is not None:
        flat = torch.cat([t.detach().reshape(-1) for t in lrs.values()])
        writer.add_scalar("inner_lr/mean", float(flat.mean()), it)
        writer.add_scalar("inner_lr/min", float(flat.min()), it)
        writer.add_scalar("inner_lr/max", float(flat.max()), it)
    auc = float(np.mean(task_aucs(v)))
    pooled = pooled_auc(v)
    writer.add_scalar("val/mean_task_auc", auc, it)
    writer.add_scalar("val/pooled_auc", pooled, it)
    result.val_auc = auc
    elapsed = time.perf_counter() - started
    result.history.append({"iteration": it, "val_auc": auc, "val_pooled_auc": pooled, "elapsed_s": elapsed})
    message = f"iteration {it}: val few-shot AUC {auc:.3f} (pooled {pooled:.3f}) after {elapsed / 60:.1f} min"
    if bar.disable:
        log.info(message)
    else:
        bar.write(message)
