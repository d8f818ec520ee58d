"""The estimator stages as units, one per (stage, pass, sequence): features -> match -> sync -> refine.

Outputs of pass k with backend b live under the label ``b-pass<k>`` (see RunLayout). Each unit's
fingerprint chains its input manifests' fingerprints with the settings it runs with; each output manifest
stores its own fingerprint and the unit's run time (``runtime_s``); refine adds them up into the
sequence's estimator runtime, which the TUM export writes as ETH3D's ``_runtime.txt``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from manifests import column_to_matrices, read_manifest, read_metadata, write_manifest
from stages.common.feature_store import FeatureStore
from stages.common.match_store import read_matches, write_matches
from stages.common.poses import orthonormalize, pose_rows

from ..context import RunContext, manifest_fingerprint
from ..fingerprint import files_fingerprint, fingerprint
from ..runner import Resources, Stage, Unit, UnitResult, unplannable_unit
from ..state import FAILED, StateStore

if TYPE_CHECKING:
    from stages.common.registration import PairRegistration
    from stages.refine.refine import RefineOutcome

# The stage code (torch, syncmatch, scipy) is imported by the units' work, in the process that runs them:
# the driver only plans. The pool's forkserver preloads it (pipeline.executors.pool.PRELOAD).

log = logging.getLogger("syncpose.pipeline")

ESTIMATOR_STAGES = ("features", "match", "sync", "refine")


def estimate_label(backend: str, pass_: int) -> str:
    return f"{backend}-pass{pass_}"


class EstimatorStep(Stage):
    """Shared planning: a unit per ingested sequence whose upstream unit did not fail."""

    upstream: str | None = None

    def __init__(self, ctx: RunContext, pass_: int = 0) -> None:
        self.ctx = ctx
        self.pass_ = pass_
        self.conf = ctx.config.estimate
        self.label = estimate_label(self.conf.features.backend, pass_)
        self.params = {"label": self.label, "pass": pass_}

    @property
    def qualifier(self) -> str:
        return self.label

    def settings(self) -> Any:
        raise NotImplementedError

    def effective_config(self) -> dict[str, Any]:
        return {"label": self.label, "settings": self.settings(), "seed": self.ctx.config.seed}

    def plan(self) -> list[Unit]:
        return [u for sequence in self.ctx.ingested_sequences() for u in self.plan_sequence(sequence)]

    def plan_sequence(self, sequence: str) -> list[Unit]:
        if self.upstream is not None:
            record = StateStore(self.ctx.layout).read(f"{self.upstream}/{self.label}/{sequence}")
            if record is not None and record.status == FAILED:
                log.info("Skipping %s %s: its %s unit failed (%s)", self.name, sequence, self.upstream, record.error)
                return []
        try:
            return [self.unit(sequence)]
        except Exception as exc:  # noqa: BLE001 - an unreadable input fails its sequence only
            return [unplannable_unit(self.name, sequence, exc, self.qualifier, self.params)]

    def unit(self, sequence: str) -> Unit:
        raise NotImplementedError

    def make_unit(self, sequence: str, inputs: dict[str, str], work: Callable[[str], UnitResult]) -> Unit:
        fp = fingerprint(self.name, {"settings": self.settings(), "seed": self.ctx.config.seed, "pass": self.pass_},
                         inputs)
        return Unit(self.name, sequence, fp, lambda: work(fp), qualifier=self.qualifier, params=self.params)

    def meta(self, fp: str, start: float, **extra: Any) -> dict[str, str]:
        return {"fingerprint": fp, "runtime_s": f"{time.perf_counter() - start:.3f}",
                **{k: v if isinstance(v, str) else json.dumps(v) for k, v in extra.items()}}


class FeaturesStep(EstimatorStep):
    name = "features"

    def settings(self) -> Any:
        return self.conf.features

    def resources(self) -> Resources:
        """The learned backend runs its backbone on a GPU where there is one (``device`` auto) or must
        (``cuda``); RootSIFT is CPU work."""
        if self.conf.features.backend != "syncmatch":
            return Resources()
        device = self.conf.features.device
        return Resources(gpu="required" if device.startswith("cuda") else "auto" if device == "auto" else "none")

    @property
    def adapts(self) -> bool:
        """A later pass on the keypoint path with a fine-tuned descriptor: adapt the earlier pass's store."""
        return self.conf.features.backend == "rootsift" and self.pass_ >= 1 and self.conf.features.checkpoint is not None

    def unit(self, sequence: str) -> Unit:
        layout = self.ctx.layout
        inputs = {"frames": manifest_fingerprint(layout.frames(sequence))}
        if self.adapts:
            return self._adapted_unit(sequence, inputs)
        if self.conf.features.backend == "syncmatch":  # new weights in the same file must redo the features
            from stages.features.learned import resolve_checkpoint

            path = resolve_checkpoint(self.conf.features.checkpoint)
            inputs["checkpoint"] = files_fingerprint([path]) if path is not None else "random"

        def work(fp: str) -> UnitResult:
            from stages.features.extract import extract_sequence

            start = time.perf_counter()
            frames = read_manifest(layout.frames(sequence), "frames")
            store_dir = layout.feature_store(self.label, sequence)
            rows = extract_sequence(frames, store_dir, self.conf.features)
            path = write_manifest("features", rows, layout.features(self.label, sequence), self.meta(fp, start))
            kept = [r["num_keypoints"] for r in rows]
            return UnitResult([store_dir, path], f"{len(rows)} frames, median {int(np.median(kept))} keypoints")

        return self.make_unit(sequence, inputs, work)

    def _adapted_unit(self, sequence: str, inputs: dict[str, str]) -> Unit:
        """The earlier pass's keypoints with descriptors recomputed by the fine-tuned model."""
        from stages.features.adapt import adapt_sequence
        from stages.train.keypoint_descriptor import describe, load_descriptor_checkpoint

        layout = self.ctx.layout
        source = estimate_label(self.conf.features.backend, self.pass_ - 1)
        checkpoint = Path(str(self.conf.features.checkpoint))
        inputs = {**inputs, "source_features": manifest_fingerprint(layout.features(source, sequence)),
                  "descriptor_model": files_fingerprint([checkpoint])}

        def work(fp: str) -> UnitResult:
            start = time.perf_counter()
            model, _ = load_descriptor_checkpoint(checkpoint)  # InputError naming the file when broken
            features = read_manifest(layout.features(source, sequence), "features")
            store_dir = layout.feature_store(self.label, sequence)
            rows = adapt_sequence(FeatureStore.from_manifest(features), features.to_pylist(), store_dir,
                                  lambda d: describe(model, d), self.conf.features)
            path = write_manifest("features", rows, layout.features(self.label, sequence), self.meta(fp, start))
            return UnitResult([store_dir, path], f"{len(rows)} frames, descriptors of {source} recomputed by {checkpoint.name}")

        return self.make_unit(sequence, inputs, work)


def _open_store(layout, label: str, sequence: str) -> FeatureStore:  # noqa: ANN001
    return FeatureStore.from_manifest(read_manifest(layout.features(label, sequence), "features"))


def _registrations(table, matches_path: Path) -> list[PairRegistration]:  # noqa: ANN001
    """The pairs manifest ``table`` as registrations, each with its inlier matches from ``matches_path``: a pair
    that the sync stage does not match again (GART skips it, cannot register it, or is off) is written out
    with these, so the refine stage still builds its tracks from them."""
    from stages.common.registration import PairRegistration

    poses, _ = column_to_matrices(table.column("cam_i_from_cam_j"))
    rows = table.select(["i", "j", "num_matches", "num_inliers", "inlier_ratio", "residual_m", "confidence",
                         "accepted", "reason", "method"]).to_pylist()
    matches = read_matches(matches_path, table.column("match_offset").to_numpy(),
                           table.column("match_count").to_numpy())
    return [PairRegistration(r["i"], r["j"], p, r["num_matches"], r["num_inliers"], r["inlier_ratio"], r["residual_m"],
                             r["confidence"], r["accepted"], r["reason"], matches=m, method=r["method"])
            for r, p, m in zip(rows, poses, matches)]


def _accepted_pairs(layout, label: str, stage: str, sequence: str  # noqa: ANN001
                    ) -> tuple[np.ndarray, list[np.ndarray]]:
    """A stage's accepted pairs of a sequence: ([P x 2] frame indices, their [M_p x 2] inlier matches)."""
    table = read_manifest(layout.pairs(label, stage, sequence), "pairs")
    table = table.filter(table.column("accepted"))
    matches = read_matches(layout.matches(label, stage, sequence), table.column("match_offset").to_numpy(),
                           table.column("match_count").to_numpy())
    return np.stack([table.column("i").to_numpy(), table.column("j").to_numpy()], axis=1), matches


class MatchStep(EstimatorStep):
    name = "match"
    upstream = "features"

    def settings(self) -> Any:
        return self.conf.match

    def unit(self, sequence: str) -> Unit:
        layout = self.ctx.layout
        inputs = {"features": manifest_fingerprint(layout.features(self.label, sequence))}

        def work(fp: str) -> UnitResult:
            from stages.match.match import match_sequence

            start = time.perf_counter()
            features = read_manifest(layout.features(self.label, sequence), "features")
            frames = read_manifest(layout.frames(sequence), "frames")
            matches_path = layout.matches(self.label, "match", sequence)
            rows, stats = match_sequence(features, matches_path, self.pass_, self.conf.match, seed=self.ctx.config.seed,
                                         frames=frames)
            path = write_manifest("pairs", rows, layout.pairs(self.label, "match", sequence), self.meta(fp, start))
            geometric = f", {stats['geometric_accepted']} of them from geometry" if stats["geometric_accepted"] else ""
            return UnitResult([matches_path, path],
                              f"{stats['accepted']} of {stats['candidates']} pairs accepted{geometric}")

        return self.make_unit(sequence, inputs, work)


class SyncStep(EstimatorStep):
    name = "sync"
    upstream = "match"

    def settings(self) -> Any:
        return {"sync": self.conf.sync, "registration": self.conf.match.registration}

    def unit(self, sequence: str) -> Unit:
        layout = self.ctx.layout
        inputs = {"pairs": manifest_fingerprint(layout.pairs(self.label, "match", sequence)),
                  "features": manifest_fingerprint(layout.features(self.label, sequence))}

        def work(fp: str) -> UnitResult:
            from stages.common.registration import pair_rows
            from stages.sync.depth_witness import DepthWitness
            from stages.sync.sync import synchronize_sequence

            start = time.perf_counter()
            frames = read_manifest(layout.frames(sequence), "frames")
            store = _open_store(layout, self.label, sequence)
            table = read_manifest(layout.pairs(self.label, "match", sequence), "pairs")
            regs = _registrations(table, layout.matches(self.label, "match", sequence))
            cameras = np.stack([frames.column(c).to_numpy().astype(np.float64)
                                for c in ("width", "height", "fx", "fy", "cx", "cy")], axis=1)
            sync = self.conf.sync
            witness = DepthWitness(frames.to_pylist(), tolerance=sync.depth_check_tolerance,
                                   floor_m=sync.depth_check_floor_m, samples=sync.depth_check_samples)
            outcome = synchronize_sequence(store, frames.column("timestamp").to_numpy(), cameras, regs,
                                           table.column("kind").to_pylist(), self.conf.match.registration,
                                           sync, seed=self.ctx.config.seed, witness=witness)
            matches_path = layout.matches(self.label, "sync", sequence)
            _, offsets = write_matches(matches_path, [r.matches for r in outcome.registrations])
            pairs = pair_rows(outcome.registrations, sequence, outcome.kinds,
                              "gart" if self.conf.sync.gart_schedule else "match", self.pass_, offsets)
            pairs_path = write_manifest("pairs", pairs, layout.pairs(self.label, "sync", sequence), {"fingerprint": fp})
            rows = pose_rows(sequence, frames.column("index").to_numpy(), frames.column("timestamp").to_numpy(),
                             orthonormalize(outcome.world_from_cam), self.conf.features.backend, self.pass_,
                             outcome.frame_confidence, outcome.pose_kind)
            path = write_manifest("poses", rows, layout.sync_poses(self.label, sequence),
                                  self.meta(fp, start, stats=outcome.stats))
            st = outcome.stats
            return UnitResult([matches_path, pairs_path, path],
                              f"{st['num_frames'] - st['frames_interpolated']}/{st['num_frames']} frames registered, "
                              f"{st['loops_accepted']} loops, {st['components']} component(s)")

        return self.make_unit(sequence, inputs, work)


class RefineStep(EstimatorStep):
    name = "refine"
    upstream = "sync"

    def settings(self) -> Any:
        return {"refine": self.conf.refine, "quality": self.conf.quality, "pass_choice": self.conf.pass_choice}

    def unit(self, sequence: str) -> Unit:
        layout = self.ctx.layout
        inputs = {"sync": manifest_fingerprint(layout.sync_poses(self.label, sequence)),
                  "pairs": manifest_fingerprint(layout.pairs(self.label, "sync", sequence))}
        previous = self._previous_pass(sequence)
        if self.conf.refine.tracks == "match":
            inputs["match_pairs"] = manifest_fingerprint(layout.pairs(self.label, "match", sequence))
        if previous is not None:
            inputs["previous_pass"] = manifest_fingerprint(layout.poses(previous, sequence))

        def work(fp: str) -> UnitResult:
            from stages.refine.consistency import depth_agreement
            from stages.refine.pass_choice import choose_pass
            from stages.refine.refine import refine_sequence

            start = time.perf_counter()
            frames = read_manifest(layout.frames(sequence), "frames")
            store = _open_store(layout, self.label, sequence)
            synced = read_manifest(layout.sync_poses(self.label, sequence), "poses")
            poses, _ = column_to_matrices(synced.column("world_from_cam"))
            kinds = synced.column("pose_kind").to_pylist()
            frame_pairs, matches = _accepted_pairs(layout, self.label, "sync", sequence)
            track_note = ""
            if self.conf.refine.tracks == "match":
                from stages.refine.track_source import choose_track_matches

                matches, swapped = choose_track_matches(frame_pairs, matches,
                                                        *_accepted_pairs(layout, self.label, "match", sequence),
                                                        self.conf.refine.tracks_min_ratio)
                track_note = f"; tracks of {swapped}/{len(matches)} pairs from the match stage"
            intrinsics = np.stack([frames.column(c).to_numpy() for c in ("fx", "fy", "cx", "cy")], axis=1)
            registered = np.array([k != "interpolated" for k in kinds])
            frame_rows = frames.to_pylist()
            outcome = refine_sequence(store, frames.column("timestamp").to_numpy(), intrinsics, poses, registered,
                                      frame_pairs.reshape(-1, 2), matches, self.conf.refine, frames=frame_rows)
            runtime = time.perf_counter() - start + sum(
                float(read_metadata(p).get("runtime_s", 0.0)) for p in (
                    layout.features(self.label, sequence), layout.pairs(self.label, "match", sequence),
                    layout.sync_poses(self.label, sequence)))
            world_from_cam = orthonormalize(outcome.world_from_cam)
            confidence = synced.column("confidence").to_numpy()
            stats = json.loads(read_metadata(layout.sync_poses(self.label, sequence)).get("stats", "{}"))
            stats["depth_agreement"] = depth_agreement(frame_rows, outcome.world_from_cam, registered,
                                                       gap=self.conf.quality.agreement_gap)
            quality = self.conf.quality.judge(stats)
            quality_row = {"sequence": sequence, "method": self.conf.features.backend, "pass": self.pass_,
                           **{k: stats.get(k) for k in QUALITY_FROM_SYNC}, "depth_agreement": stats["depth_agreement"],
                           "refinement": outcome.kept, "refinement_gain": outcome.gain,
                           "poses_from_pass": self.pass_, "runtime_s": runtime,
                           **calibration_columns(outcome, frame_rows[0].get("colour_from_depth") if frame_rows else None),
                           **quality}
            choice_note = ""
            earlier = read_manifest(layout.poses(previous, sequence), "poses") if previous is not None else None
            if earlier is not None and earlier.num_rows != frames.num_rows:
                log.warning("%s: pass %d has %d poses for %d frames; not compared with pass %d", sequence,
                            self.pass_ - 1, earlier.num_rows, frames.num_rows, self.pass_)
                earlier = None
            if earlier is not None:
                earlier_poses, _ = column_to_matrices(earlier.column("world_from_cam"))
                choice = choose_pass(frame_rows, world_from_cam, earlier_poses, self.conf.pass_choice,
                                     self.conf.refine.odometry)
                if choice.keep_new:
                    quality_row.update(depth_residual=choice.residual_new,
                                       depth_residual_rejected=choice.residual_previous,
                                       pass_choice_signal=choice.signal)
                else:  # carry the earlier pass's poses and verdict forward
                    earlier_quality = read_manifest(layout.quality(previous, sequence), "quality").to_pylist()[0]
                    source_pass = earlier_quality.get("poses_from_pass")
                    quality_row = {**earlier_quality, "pass": self.pass_, "runtime_s": runtime,
                                   "poses_from_pass": self.pass_ - 1 if source_pass is None else source_pass,
                                   "depth_residual": choice.residual_previous,
                                   "depth_residual_rejected": choice.residual_new,
                                   "pass_choice_signal": choice.signal}
                    world_from_cam, kinds = earlier_poses, earlier.column("pose_kind").to_pylist()
                    confidence = earlier.column("confidence").to_numpy()
                    quality = {k: quality_row[k] for k in ("likely_failed", "reason")}
                    choice_note = (f"; kept pass {quality_row['poses_from_pass']}'s poses ({choice.signal} score "
                                   f"{choice.residual_previous:.4g} vs {choice.residual_new:.4g} on {choice.pairs} "
                                   f"frame pairs, t {choice.t_statistic:+.2f})")  # set whenever pass k - 1 is kept
            if self.conf.features.backend == "rootsift" and self.pass_ >= 1 and self.conf.features.checkpoint:
                from stages.train.keypoint_finetune import holdout_quality  # the fine-tuning's held-aside check

                quality_row.update(holdout_quality(self.conf.features.checkpoint, sequence))
            rows = pose_rows(sequence, frames.column("index").to_numpy(), frames.column("timestamp").to_numpy(),
                             world_from_cam, self.conf.features.backend, self.pass_, confidence, kinds)
            quality_path = write_manifest("quality", [quality_row], layout.quality(self.label, sequence), {"fingerprint": fp})
            path = write_manifest("poses", rows, layout.poses(self.label, sequence),
                                  {"fingerprint": fp, "runtime_s": f"{runtime:.3f}"})
            flag = f"; likely failed: {quality['reason']}" if quality["likely_failed"] else ""
            return UnitResult([quality_path, path], f"refinement {outcome.kept}{track_note}{choice_note}{flag}")

        return self.make_unit(sequence, inputs, work)

    def _previous_pass(self, sequence: str) -> str | None:
        """The label of the pass before this one when its poses exist and pass choice is on, else None."""
        if self.pass_ == 0 or not self.conf.pass_choice.enabled:
            return None
        label = estimate_label(self.conf.features.backend, self.pass_ - 1)
        paths = (self.ctx.layout.poses(label, sequence), self.ctx.layout.quality(label, sequence))
        return label if all(p.exists() for p in paths) else None


def calibration_columns(outcome: RefineOutcome, registration: list[float] | None = None) -> dict[str, Any]:
    """The quality manifest's self-calibration block: the joint refinement's estimate (null when it did not
    run), the rolling-shutter readout of the kept bundle adjustment (null when none was kept) and why the kept
    refinement won. ``registration``: the frames' ``colour_from_depth`` (row-major 16) that ingest re-registered
    the depth with; the recorded offset is then the joint's (relative to the re-registered depth) after it."""
    from stages.refine.joint import Calibration

    calib = outcome.calibration
    columns: dict[str, Any] = {"refinement_reason": outcome.reason, "calib_readout_s": outcome.readout_s}
    if calib is None and registration is None:
        return columns
    if calib is None:
        calib = Calibration()
    if registration is not None:
        calib = dataclasses.replace(calib, colour_from_depth=np.asarray(calib.colour_from_depth)
                                    @ np.asarray(registration, dtype=np.float64).reshape(4, 4))
    columns.update(calib_offset_m=calib.offset_m(), calib_offset_deg=calib.offset_deg(),
                   calib_colour_from_depth=[float(v) for v in np.asarray(calib.colour_from_depth).ravel()],
                   calib_depth_scale=calib.depth_scale, calib_time_offset_s=calib.time_offset_s)
    return columns


QUALITY_FROM_SYNC = ("num_frames", "min_pairs", "share_with_min_pairs", "median_residual_m", "median_residual_deg",
                     "loops_proposed", "loops_accepted", "loops_rejected", "pairs_dropped_by_sync",
                     "pairs_rejected_by_depth", "short_pair_breaks", "components", "frames_interpolated")


def estimator_steps(ctx: RunContext, pass_: int = 0) -> list[EstimatorStep]:
    return [FeaturesStep(ctx, pass_), MatchStep(ctx, pass_), SyncStep(ctx, pass_), RefineStep(ctx, pass_)]


def output_path(step: EstimatorStep, sequence: str) -> Path:
    """The manifest a unit of ``step`` writes for ``sequence`` (for status and tests)."""
    layout = step.ctx.layout
    return {"features": layout.features(step.label, sequence), "match": layout.pairs(step.label, "match", sequence),
            "sync": layout.sync_poses(step.label, sequence), "refine": layout.poses(step.label, sequence)}[step.name]
