"""The :class:`Trainer` of `just train` (:mod:`mrpe_dr.train`, whose docstring says what one step
does and how a run resumes): it builds the data, the references, the renderer of the targets,
the network, the loss and AdamW from a :class:`~mrpe_dr.train.config.TrainConfig`, and
:meth:`Trainer.run` trains, checkpoints, logs and resumes."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import torch
import torch.distributed as dist

from .. import runs
from ..checkpoint import load_checkpoint, save_checkpoint
from ..config import ConfigError, save_resolved, to_dict
from ..data import bop
from ..data.augment import occlusion_paste
from ..data.dataset import QueryCropDataset, collate
from ..data.meshes import load_meshes
from ..data.symmetries import symmetry_tensors
from ..geometry import canonical_symmetric_pose
from ..model import MRPE, ReferenceBank
from ..model.extractor import FEATURE_SIZE
from ..model.losses import MRPELoss
from .config import RESUMABLE_KEYS, TrainConfig
from .log import advance_bar, append_jsonl, last_logged_step, plot_log, progress_bar, truncate_log
from .modes import eval_mode, freeze_batchnorm
from .optim import clip_grad_norms, optimizer_groups, set_adamw_fused
from .schedule import StepSampler, lr_factor, lr_lambda, occlusion_generator

__all__ = ["Trainer", "sigterm_as_interrupt"]


@contextmanager
def sigterm_as_interrupt():
    """Within the block, SIGTERM (``kill``, a job scheduler's stop, the end of a session) raises
    KeyboardInterrupt in the main thread, so a stopped run writes the checkpoint of its step as
    Ctrl-C does instead of losing the steps since the last one; the previous handler comes back
    after. Outside the main thread (where no handler can be set) it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    prev = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, prev)


class _Timer:
    """Accumulates wall time per named stage (forward hooks + explicit scopes)."""

    def __init__(self):
        self.t: dict[str, float] = {}
        self._open: dict[str, float] = {}

    @contextmanager
    def scope(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.t[name] = self.t.get(name, 0.0) + time.perf_counter() - t0

    def hook(self, module: torch.nn.Module, name: str) -> None:
        module.register_forward_pre_hook(lambda *a: self._open.__setitem__(name, time.perf_counter()))

        def post(*a):
            self.t[name] = self.t.get(name, 0.0) + time.perf_counter() - self._open.pop(name)
        module.register_forward_hook(post)

    def pop(self) -> dict[str, float]:
        out, self.t = self.t, {}
        return out


class Trainer:
    """Builds everything from a :class:`TrainConfig`; :meth:`run` trains (resuming if asked)."""

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self._setup_process()
        self._build_data()
        self._build_model()
        self._build_optim()

    def _setup_process(self) -> None:
        """Threads, device and variant checks, and the process group under torchrun."""
        cfg = self.cfg
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.distributed = self.world > 1
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        runs.check_device(cfg.device, error=ConfigError)
        runs.check_variant(self._variant(), error=ConfigError)
        if self.distributed and not dist.is_initialized():
            dist.init_process_group("nccl" if cfg.device == "cuda" else "gloo")
        self.device = torch.device(cfg.device if cfg.device == "cpu"
                                   else f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}")

    def _variant(self) -> str:
        """The Mitsuba variant: ``variant``, else llvm_ad_rgb on cpu and cuda_ad_rgb on cuda."""
        return self.cfg.variant or ("cuda_ad_rgb" if self.cfg.device == "cuda" else "llvm_ad_rgb")

    def _build_data(self) -> None:
        """The objects, the training crops (offline split or online rendering), diameters,
        symmetries, surface colours ('rgb'), the references and the renderer of the targets."""
        cfg = self.cfg
        root = Path(cfg.data.dataset)
        infos = bop.load_models_info(bop.models_info_path(root))
        # sorted: the AdaIN rows, obj_index and the ReferenceBank rows all follow this order
        self.obj_ids = sorted(int(o) for o in cfg.data.obj_ids) if cfg.data.obj_ids else sorted(infos)
        self.dataset = self._dataset(root)
        if cfg.data.max_samples:
            self.dataset.items = self.dataset.items[:cfg.data.max_samples]
        self.diameters = torch.tensor([infos[o]["diameter"] / 1000.0 for o in self.obj_ids])
        self.sym_R, self.sym_t = symmetry_tensors(infos, self.obj_ids, cfg.sym_step)
        self.refs_dir = cfg.data.refs or str(root / "refs")
        self.colors = None
        if cfg.model.extractor.feature == "rgb":
            from ..render.colors import SurfaceColors

            self.colors = SurfaceColors.from_dataset(root, self.obj_ids)
        self.refs = ReferenceBank.from_refs(self.refs_dir, self.obj_ids, self.colors).to(self.device)
        from ..render import FeatureRenderer

        self.renderer = FeatureRenderer(load_meshes(root, self.obj_ids), variant=self._variant())

    def _dataset(self, root: Path):
        """The training crops: :class:`~mrpe_dr.synth.online.OnlineCropDataset` with
        ``data.online``, else :class:`~mrpe_dr.data.dataset.QueryCropDataset` of the split."""
        cfg = self.cfg
        aug = dict(dzi_shift=cfg.aug.dzi_shift if cfg.aug.dzi else 0.0,
                   dzi_scale=cfg.aug.dzi_scale if cfg.aug.dzi else 0.0,
                   color_jitter=cfg.aug.color_strength if cfg.aug.color else 0.0, seed=cfg.seed)
        if not cfg.data.online:
            return QueryCropDataset(
                root, cfg.data.split, self.obj_ids, input_size=cfg.model.extractor.input_size,
                min_visib_fract=cfg.data.min_visib_fract, bbox_key=cfg.data.bbox_key, train=True,
                cache_mb=cfg.data.image_cache_mb, **aug)
        if cfg.data.bbox_key != "bbox_visib":
            raise ConfigError("key 'data.bbox_key': online rendering crops around bbox_visib only")
        if cfg.data.max_samples:
            raise ConfigError("key 'data.max_samples': online rendering has no fixed training "
                              "instances to keep (set data.online=false or max_samples=0)")
        from ..synth.online import OnlineCropDataset

        return OnlineCropDataset(
            root, self.obj_ids, input_size=cfg.model.extractor.input_size,
            min_visib_fract=cfg.data.min_visib_fract, train=True,
            length=cfg.optim.batch_size * cfg.optim.steps, spp=cfg.data.online_spp or None,
            threads=cfg.data.online_threads, **aug)

    def _build_model(self) -> None:
        """The network (seeded by ``seed``; DDP-wrapped under torchrun), the loss and the stage
        timers."""
        cfg = self.cfg
        cfg.model.extractor.n_objects = len(self.obj_ids)
        torch.manual_seed(cfg.seed)
        self.model = MRPE(cfg.model).to(self.device)
        self.model.set_compute_device(self.device)  # the extractor alone (warm-up, heads tail) too
        self.net = self.model
        if self.distributed:
            self.net = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=None if cfg.device == "cpu" else [self.device.index])
        self.criterion = MRPELoss(cfg.loss)
        self.timer = _Timer()
        self.timer.hook(self.model.extractor, "extractor")
        self.timer.hook(self.model.multi_head, "multi_head")
        self.timer.hook(self.model.single_head, "single_head")

    def _build_optim(self) -> None:
        """AdamW, the warm-up + cosine schedule, the step counters and the output folder."""
        cfg = self.cfg
        ext = {id(p) for p in self.model.extractor.parameters()}
        self.param_parts = {"extractor": list(self.model.extractor.parameters()),
                            "heads": [p for p in self.model.parameters() if id(p) not in ext]}
        self.opt = torch.optim.AdamW(optimizer_groups(self.param_parts, cfg.optim.lr,
                                                      cfg.optim.heads_lr_mult),
                                     lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
        set_adamw_fused(self.opt, cfg.optim.fused)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, lr_lambda(cfg.optim))
        self.step = 0
        self.train_time = 0.0  # summed step wall time (s), kept in the checkpoint
        self.clock = time.perf_counter  # the clock of the step times and the time budget
        self.out = Path(cfg.out)

    # -- rendering on the torch side ---------------------------------------------------------
    def render(self, obj_ids, R, t, K, height, width):
        """FeatureRenderer.render on CPU tensors, results on the training device (timed)."""
        with self.timer.scope("render"):
            out = self.renderer.render(obj_ids.cpu(), R.detach().cpu().float(), t.detach().cpu().float(),
                                       K.detach().cpu().float(), height, width)
            if self.colors is not None:
                out = self.colors.add_to(out, obj_ids.cpu())
            return {k: v.to(self.device) for k, v in out.items()}

    def state(self, weights_only: bool = False) -> dict:
        """The checkpoint: everything the estimator needs, and (unless ``weights_only``) the
        optimiser and scheduler state that ``resume`` needs."""
        st = {"model": self.model.state_dict(), "model_config": to_dict(self.cfg.model),
              "obj_ids": list(self.obj_ids), "n_freqs": self.cfg.model.extractor.n_freqs,
              "feature": self.cfg.model.extractor.feature, "refs_dir": self.refs_dir,
              "dataset": self.cfg.data.dataset, "config": to_dict(self.cfg), "step": self.step,
              "train_time_s": self.train_time}
        if not weights_only:
            st.update(optimizer=self.opt.state_dict(), scheduler=self.sched.state_dict())
        return st

    def load(self, path) -> None:
        ck = load_checkpoint(path, map_location=self.device)
        if [int(o) for o in ck["obj_ids"]] != [int(o) for o in self.obj_ids]:
            raise ConfigError(f"{path}: checkpoint objects {ck['obj_ids']} differ from the config's "
                              f"{self.obj_ids}; use another `out` or resume=false")
        self.model.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["optimizer"])
        set_adamw_fused(self.opt, self.cfg.optim.fused)  # the saved groups carry the old choice
        self.sched.load_state_dict(ck["scheduler"])
        self.step = int(ck["step"])
        self.train_time = float(ck.get("train_time_s", 0.0))

    def updates_done(self) -> int | None:
        """How many whole steps the weights hold: ``self.step``, or one more when a step has
        finished its update but the loop has not counted it yet; None when the optimizer has
        begun an update that the scheduler has not closed (a half-applied step). Read from the
        optimizer's and the scheduler's own counters (AdamW's per-parameter ``step`` is counted
        up before that parameter changes)."""
        n_sched = int(self.sched.last_epoch)
        n_opt = max((int(st["step"]) for st in self.opt.state.values() if "step" in st), default=0)
        if n_opt > n_sched or n_sched not in (self.step, self.step + 1):
            return None
        return n_sched

    def save_interrupted(self, ck_path: Path, row: dict) -> None:
        """On Ctrl-C (rank 0): write ``ck_path`` at the steps done, with the log line of that step
        (``row``, when it is that step's and not logged yet), so that a rerun resumes there and
        not at the previous ``ckpt_every`` checkpoint. An interrupt inside a weight update
        keeps the previous checkpoint (the weights are then half a step)."""
        done = self.updates_done()
        if done is None:
            print(f"train: interrupted inside the weight update of step {self.step + 1}; "
                  f"{ck_path} keeps the last checkpoint", file=sys.stderr, flush=True)
            return
        self.step = done
        for g in self.opt.param_groups:  # the rate of the next step, as the loop would set it
            g["lr"] = g["initial_lr"] * lr_factor(self.cfg.optim, self.step, self.time_frac())
        log = self.out / "log.jsonl"
        if row.get("step") == self.step and last_logged_step(log) < self.step:
            append_jsonl(log, row)
        save_checkpoint(ck_path, self.state())
        print(f"train: interrupted at step {self.step}; wrote {ck_path}", file=sys.stderr,
              flush=True)

    def init_weights(self, path) -> None:
        """``init_from``: the model weights of checkpoint ``path`` (same objects), a shared
        extractor expanded into this model's per-object parts (:func:`expand_shared_state`)."""
        from ..model.extractor import expand_shared_state

        ck = load_checkpoint(path, map_location=self.device)
        if [int(o) for o in ck["obj_ids"]] != [int(o) for o in self.obj_ids]:
            raise ConfigError(f"key 'init_from': {path} was trained on objects {ck['obj_ids']}, "
                              f"the config's data has {self.obj_ids}")
        sd = ck["model"]
        if any(k.startswith("extractor.parts.") for k in self.model.state_dict()) and \
                not any(k.startswith("extractor.parts.") for k in sd):
            try:
                sd = expand_shared_state(sd, self.model.extractor, prefix="extractor.")
            except ValueError as e:
                raise ConfigError(f"key 'init_from': {path}: {e}") from None
        try:
            self.model.load_state_dict(sd)
        except RuntimeError as e:
            raise ConfigError(f"key 'init_from': {path} does not fit model: {str(e)[:400]}") from None

    # -- one step ----------------------------------------------------------------------------
    def batch_target(self, batch: dict, occlusion: bool) -> tuple[dict, torch.Tensor, dict,
                                                                 torch.Tensor, torch.Tensor]:
        """A batch of crops on the device and what its losses compare against:
        ``(b, image, target, sym_R, sym_t)``. The feature target is rendered by Mitsuba at the
        (canonical, with ``loss.sym_canonical``) ground-truth pose; ``occlusion``: paste the
        occluders of this step (``aug.occlusion``) into ``image`` and the modal mask."""
        cfg, dev = self.cfg, self.device
        b = {k: v.to(dev) for k, v in batch.items()}
        oi = b["obj_index"]
        sym_R, sym_t = self.sym_R.to(dev)[oi], self.sym_t.to(dev)[oi]
        R_g, t_g = b["R"], b["t"]
        if cfg.loss.sym_canonical:  # the feature target at the canonical symmetric pose
            R_g, t_g, _ = canonical_symmetric_pose(R_g, t_g, sym_R, sym_t)
        gt = self.render(b["obj_id"], R_g, t_g, b["K"], FEATURE_SIZE, FEATURE_SIZE)
        modal = b["mask_visib"] * gt["mask"]
        image = b["image"]
        if occlusion:
            g = occlusion_generator(cfg.seed, self.step, self.world, self.rank)
            image, modal, _ = occlusion_paste(image.cpu(), b["mask_visib_in"].cpu(), modal.cpu(), g,
                                              prob=cfg.aug.occlusion_prob)
            image, modal = image.to(dev), modal.to(dev)
        target = {"G": self.model.encode(gt["coords"], gt["mask"], R_g, b["K"], gt.get("color")), "mask_visib": modal,
                  "mask": gt["mask"], "R": b["R"], "t": b["t"], "K": b["K"],
                  "diameter": self.diameters.to(dev)[oi]}
        gw = self.feature_weights()
        if gw is not None:
            target["G_weight"] = gw.to(dev)
        return b, image, target, sym_R, sym_t

    def batch_losses(self, batch: dict) -> dict:
        """The loss parts of a training step on ``batch`` (as logged: ``total``, ``L_G``,
        ``pose_candidates``, .., the per-frequency ``L_G_f*``), without gradient, update or
        occlusion paste, the whole network with ``n_iters_train`` refinement iterations and in
        the mode it is in (``model.eval()``: BatchNorm's running statistics, as at test). For the
        loss on held-out crops beside the training loss (:mod:`mrpe_dr.eval.losses`)."""
        with torch.no_grad():
            b, image, target, sym_R, sym_t = self.batch_target(batch, occlusion=False)
            out = self.model(image, b["obj_index"], b["K"], self.refs, render_fn=self.render,
                             n_iters=self.cfg.model.n_iters_train)
            _, parts = self.criterion(out, target, sym_R, sym_t)
        parts.update(self.frequency_parts(out, target))
        return parts

    def train_step(self, batch: dict) -> dict:
        cfg = self.cfg
        b, image, target, sym_R, sym_t = self.batch_target(batch, occlusion=cfg.aug.occlusion)
        oi = b["obj_index"]
        warm, heads_only = self.in_extractor_warmup(), self.in_heads_tail()
        if warm:
            ext = self.model.extractor(image, oi)
            loss, parts = self.criterion.features_only(ext, target)
        elif heads_only:  # the frozen extractor's feature, as at test (eval mode, no gradient)
            with torch.no_grad(), eval_mode(self.model.extractor):
                ext = self.model.extractor(image, oi)
            out = self.model(image, oi, b["K"], self.refs, render_fn=self.render, ext=ext)
            loss, parts = self.criterion(out, target, sym_R, sym_t)  # L_G, L_E, L_M: logged only
        else:
            out = self.net(image, oi, b["K"], self.refs, render_fn=self.render)
            loss, parts = self.criterion(out, target, sym_R, sym_t)
        with self.timer.scope("backward"):
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            if (warm or heads_only) and self.distributed:  # ran outside DDP: average by hand
                for p in self.param_parts["extractor" if warm else "heads"]:
                    if p.grad is not None:
                        dist.all_reduce(p.grad)
                        p.grad /= self.world
            # the norms before clipping; a dead or exploding part shows here
            norms = clip_grad_norms(self.param_parts, cfg.optim.grad_clip, cfg.optim.grad_clip_per_part)
            self.opt.step()
            self.sched.step()
        parts.update(grad_norm=norms["total"], grad_norm_extractor=norms["extractor"],
                     grad_norm_heads=norms["heads"])
        parts.update(self.frequency_parts(ext if warm else out, target))
        return parts

    def frequency_parts(self, out: dict, target: dict) -> dict:
        """PE models: the unweighted L_G and L_E of each frequency (``L_G_f0``.., ``L_E_f0``..),
        comparable across runs whatever ``pe_freq_weights`` or the curriculum weigh."""
        e = self.cfg.model.extractor
        if not e.feature.startswith("pe"):
            return {}
        from ..model.losses import per_frequency_l1

        with torch.no_grad():
            G, G_gt, m = out["G"], target["G"], target["mask_visib"]
            lg = per_frequency_l1(G, G_gt, m, e.n_freqs)
            le = per_frequency_l1(out["E"], (G - G_gt).abs(), m, e.n_freqs)
        return {**{f"L_G_f{k}": round(float(v), 5) for k, v in enumerate(lg)},
                **{f"L_E_f{k}": round(float(v), 5) for k, v in enumerate(le)}}

    def set_time_lr(self) -> None:
        """With a time budget, the learning rate of the next step from the elapsed share of the
        budget (overrides what LambdaLR set from the step)."""
        if self.cfg.optim.time_budget_min > 0:
            f = lr_factor(self.cfg.optim, self.step, self.time_frac())
            for g in self.opt.param_groups:
                g["lr"] = g["initial_lr"] * f

    # -- schedule ----------------------------------------------------------------------------
    def time_frac(self) -> float | None:
        """Elapsed share of the time budget (None without one)."""
        budget = 60.0 * self.cfg.optim.time_budget_min
        return min(1.0, self.train_time / budget) if budget > 0 else None

    def progress(self) -> float:
        """Share of training done: of the time budget if there is one, else of ``steps``."""
        tf = self.time_frac()
        return tf if tf is not None else self.step / self.cfg.optim.steps

    def feature_weights(self) -> torch.Tensor | None:
        """Channel weights of L_G / L_E now (feature 'pe' with ``loss.pe_freq_weights`` or
        ``loss.pe_curriculum``), None when all are equal."""
        lc, e = self.cfg.loss, self.cfg.model.extractor
        if e.feature != "pe" or (lc.pe_freq_weights is None and lc.pe_curriculum <= 0):
            return None
        from ..model.losses import pe_channel_weights, pe_frequency_weights

        return pe_channel_weights(pe_frequency_weights(e.n_freqs, self.progress(), lc.pe_curriculum,
                                                       lc.pe_freq_weights))

    def in_extractor_warmup(self) -> bool:
        """Whether this step trains the extractor alone (``optim.extractor_warmup``)."""
        return self.progress() < self.cfg.optim.extractor_warmup

    def in_heads_tail(self) -> bool:
        """Whether this step trains the pose heads alone on the frozen extractor
        (``optim.heads_tail``)."""
        h = self.cfg.optim.heads_tail
        return h > 0 and self.progress() >= 1.0 - h

    def finished(self) -> bool:
        """``steps`` reached, or the time budget spent."""
        tf = self.time_frac()
        return self.step >= self.cfg.optim.steps or (tf is not None and tf >= 1.0)

    def loader(self, start: int):
        sampler = StepSampler(len(self.dataset), self.cfg.optim.batch_size, self.cfg.optim.steps,
                              start, self.cfg.seed, self.rank, self.world)
        nw = self.cfg.data.num_workers
        return torch.utils.data.DataLoader(self.dataset, batch_sampler=sampler, collate_fn=collate,
                                           num_workers=nw, persistent_workers=False,
                                           prefetch_factor=2 if nw else None,
                                           # Dr.Jit's threads do not survive fork()
                                           multiprocessing_context="spawn" if nw else None)

    def identity(self) -> dict:
        """What a run's checkpoint depends on (:mod:`mrpe_dr.runs`): the config without the keys
        a resumed run may change (:data:`RESUMABLE_KEYS`), the dataset's annotations of the
        training split and the references' index."""
        cfg = to_dict(self.cfg)
        for k in RESUMABLE_KEYS:
            node = cfg
            *parents, last = k.split(".")
            for p in parents:
                node = node[p]
            node.pop(last, None)
        refs_json = Path(self.refs_dir) / "refs.json"
        return {"command": "train", "config": cfg, "obj_ids": list(self.obj_ids),
                "dataset": os.path.abspath(self.cfg.data.dataset),
                "dataset_digest": runs.dataset_digest(self.cfg.data.dataset, self.cfg.data.split),
                "refs_sha256": runs.file_sha256(refs_json) if refs_json.is_file() else ""}

    def run(self) -> dict:
        """Train (resuming from ``out/last.pt`` when ``resume``); rank 0 holds ``out/.run.lock``
        and records the run's identity in ``out/run.json``: a resume with other inputs or
        settings is refused. Ctrl-C and SIGTERM stop it with the checkpoint of the step it was
        at (:func:`sigterm_as_interrupt`)."""
        with contextlib.ExitStack() as stack:
            stack.enter_context(sigterm_as_interrupt())
            if self.rank == 0:
                runs.check_writable_dir(self.out, "out", error=ConfigError)
                runs.claim_folder(self.out, "train", error=ConfigError)
                stack.enter_context(runs.RunLock(self.out, ".run.lock", "train",
                                                 error=ConfigError))
            return self._run()

    def _run(self) -> dict:
        cfg = self.cfg
        main_rank = self.rank == 0
        ck_path = self.out / "last.pt"
        self._start(ck_path)
        self.model.train()
        if cfg.freeze_bn:
            freeze_batchnorm(self.model)
        it = iter(self.loader(self.step))
        bar = self._progress_bar() if main_rank and cfg.progress else None
        last = {}
        try:
            while not self.finished():
                last = self._timed_step(it)
                if main_rank:
                    self._after_step(last, bar, ck_path)
        except KeyboardInterrupt:  # Ctrl-C: keep the steps done (cli_call says how to resume)
            if bar is not None:
                bar.close()
            if main_rank:
                self.save_interrupted(ck_path, last)
            raise
        if bar is not None:
            bar.close()
        if self.distributed:
            dist.barrier()
        return last

    def _start(self, ck_path: Path) -> None:
        """Before the first step: check (resume) and record the run's identity (rank 0), load the
        checkpoint or the ``init_from`` weights, write config.yaml and cut the log back to the
        step resumed from."""
        cfg = self.cfg
        main_rank = self.rank == 0
        resuming = cfg.resume and ck_path.exists()
        if main_rank:
            ident = self.identity()
            fresh = (f"choose another out=..., or pass resume=false to start over (this "
                     f"replaces {ck_path})")
            if resuming:
                try:
                    runs.check_identity(self.out, ident, fresh, error=ConfigError,
                                        added_defaults={"config": to_dict(TrainConfig())})
                except runs.RunError as e:
                    raise ConfigError(str(e)) from None
            runs.write_identity(self.out, ident)
        if resuming:
            self.load(ck_path)
        elif cfg.init_from:
            self.init_weights(cfg.init_from)
        if main_rank:
            save_resolved(cfg, self.out)
            truncate_log(self.out / "log.jsonl", self.step)

    def _progress_bar(self):
        """A tqdm bar over the steps, or over the time budget's seconds."""
        cfg = self.cfg
        return progress_bar(cfg.optim.steps, self.step, 60 * cfg.optim.time_budget_min,
                            self.train_time, "train")

    def _timed_step(self, it) -> dict:
        """One step on the loader's next batch; returns its log line (losses, lr, times)."""
        t0 = self.clock()
        with self.timer.scope("data"):
            batch = next(it)
        parts = self.train_step(batch)
        self.step += 1
        dt = self.clock() - t0
        if self.distributed:  # every rank must stop at the same step
            t = torch.tensor([dt], dtype=torch.float64)
            dist.all_reduce(t, op=dist.ReduceOp.MAX)
            dt = float(t)
        self.train_time += dt
        self.set_time_lr()
        times = self.timer.pop()
        lrs = {"lr": self.opt.param_groups[0]["lr"]}
        if len(self.opt.param_groups) > 1:
            lrs["lr_heads"] = self.opt.param_groups[1]["lr"]
        return {"step": self.step, **lrs, "s_per_step": dt,
                "train_time_s": self.train_time, **parts,
                **{f"t_{k}": v for k, v in times.items()}}

    def _after_step(self, last: dict, bar, ck_path: Path) -> None:
        """Rank 0 after a step: the bar, the log line, the checkpoint and the snapshot."""
        cfg = self.cfg
        if bar is not None:
            advance_bar(bar, 60 * cfg.optim.time_budget_min, self.train_time)
            bar.set_postfix(loss=f"{last['total']:.3f}", feat=f"{last['feat']:.3f}",
                            cand=f"{last['pose_candidates']:.3f}",
                            ref=f"{last['pose_refined']:.3f}", s_step=f"{last['s_per_step']:.2f}")
        done = self.finished()
        if self.step % cfg.log_every == 0 or done:
            append_jsonl(self.out / "log.jsonl", last)
        if self.step % cfg.ckpt_every == 0 or done:
            save_checkpoint(ck_path, self.state())
            plot_log(self.out)
        if cfg.snapshot_every and self.step % cfg.snapshot_every == 0:
            save_checkpoint(self.out / "snapshots" / f"step_{self.step:06d}.pt",
                            self.state(weights_only=True))
