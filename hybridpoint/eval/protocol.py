"""The calibrated protocol: every method at its own operating point, chosen on validation
locations by one rule, then run once on test locations, with controls, rotation accuracy and
bootstrap intervals (``hybrid-eval --calibrate`` / ``--calibration``; docs/evaluation.md).

Two steps over one or more ``hybrid`` sets (pooled):

1. **Calibrate** (validation sets). For every method of ``methods`` and every fisheye scale of
   ``scales`` (``METHOD@rect``: every scale of ``rect_scales`` of the rectified-views
   control), features are extracted once at the floor of the method's threshold grid
   (``MethodConfig.detect_floor``) and scored at every threshold of its grid (learned
   methods; the OpenCV detectors keep their own defaults and only get a scale). The threshold
   is a minimum on the score the method reports for each keypoint (ALIKED: the sub-pixel
   refined score, which differs from the score its detection threshold compares), applied to
   the floor's keypoints, so one extraction serves the whole grid; a model ships it as
   ``InferenceConfig.min_score`` with its detection threshold at the floor, which gives exactly
   the keypoints scored here (tests/hybridpoint/eval/test_protocol.py). The rule, the same
   for every method: the highest MMS@3 among the (scale, threshold) points whose correct
   matches per pair are at least ``min_correct_vs_sift`` times SIFT's at scale 1 on the same
   pairs (the most correct matches when no point qualifies). Ties go to the smaller scale.
   Written to ``calibration.json``.
2. **Evaluate** (test sets, once per model). Each method at its calibrated point (``cal``,
   budget 1000/300) and at fixed keypoint counts with no threshold (``k1000`` = 1000/300,
   ``k500`` = 500/150) at its calibrated scale; per pair the relative rotation from the
   matches (2-point RANSAC on bearings, eval/rotation.py). ``results.json`` holds every pair;
   ``summary.json`` the tables (all pairs, per location, per set, per view-angle group), the
   headline (ours against the best calibrated peer on these pairs, with 95% bootstrap
   intervals over locations and over fisheye images) and seed groups (labels ``NAME-sN``).

A *peer* is every method that is not a checkpoint of ours: the untrained start
(``start``), the OpenCV and learned baselines and their rectified variants.
"""

from __future__ import annotations

import dataclasses
import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..config import to_dict, validate
from ..geometry.cameras import camera_from_json
from ..io import InputError, read_json, remove_temps, write_json_atomic, write_text_atomic
from ..shards import ShardSet
from . import metrics
from .base import Features, MethodConfig
from .evaluate import FeatureCache, _group_order, _json_safe, axis_group, chunk_images, view_mapping
from .matching import build_matcher, check_matcher
from .methods import METHOD_KINDS, HybridPointMethod, MethodSpec, build_method, parse_methods
from .protocol_report import render_summary
from .rotation import pair_rotation

ROT_AUC = (0.25, 0.5, 1.0)  # degrees
REFERENCE = "sift@1"  # the variant whose correct matches set the calibration's floor


@dataclass
class ProtocolConfig:
    methods: str = "ours,start,sift,orb,akaze,brisk,aliked-t16,disk,sift@rect,start@rect"
    checkpoint: str = ""  # the checkpoint of "ours" ("" = the shipped model)
    scales: tuple[float, ...] = (1.0, 1.5, 2.0, 2.5)  # fisheye scales every method is calibrated over
    rect_scales: tuple[float, ...] = (1.0, 1.5, 2.0)  # scales of the rectified views (METHOD@rect)
    eps: tuple[float, ...] = (3.0, 5.0)
    budget: tuple[int, int] = (1000, 300)  # fisheye / perspective keypoints of the calibrated point
    counts: tuple[tuple[int, int], ...] = ((1000, 300), (500, 150))  # fixed-count points, no threshold
    min_correct_vs_sift: float = 1.2  # the calibration rule's floor (correct matches vs SIFT at scale 1)
    extra: str = ""  # test step: more points, "VARIANT:THRESHOLD" comma list (e.g. ours@2:0.15, the old rule)
    rotation_px: float = 3.0  # RANSAC inlier threshold, in perspective pixels
    ransac_iterations: int = 500
    bootstrap: int = 2000  # bootstrap resamples of the intervals
    seed: int = 0  # RANSAC and bootstrap draws
    ours: str = "ours"  # the label of the headline model
    # test step: "A,B", two methods or seed groups (labels A-sN) whose per-pair difference (seeds
    # averaged per pair) is bootstrapped, over all pairs and per view-angle group (the ablation)
    compare: str = ""
    axis_edges: tuple[float, ...] = (30.0, 60.0)
    chunk: int = 16
    limit: int = 0  # per set: only the first N samples (0 = all)
    # mnn (mutual nearest neighbours, the paper's), ratio (Lowe 0.8 + mutual) or lightglue (every method's
    # pairs; the calibration's SIFT reference is matched with mnn under lightglue, which has no SIFT weights)
    matcher: str = "mnn"
    method: MethodConfig = field(default_factory=lambda: MethodConfig(detect_floor=True))

    def validate(self) -> ProtocolConfig:
        """InputError naming the option of the first bad value; else self."""
        if self.compare:
            compare_names(self.compare)
        check_matcher(self.matcher)
        return self


def compare_names(compare: str) -> list[str]:
    """The two arms of ``--compare A,B``; InputError for anything else."""
    names = [n.strip() for n in compare.split(",") if n.strip()]
    if len(names) != 2:
        raise InputError(f"--compare: expected two methods or seed groups 'A,B', got {compare!r}")
    return names


def _has_fisheye_rule(method) -> bool:
    """Whether ``method`` is a checkpoint whose family applies its own fisheye rule (models/extractor.py),
    the aliked family's: a rule ``METHOD@S:T`` of ``--extra`` sets that rule's scale and threshold."""
    return isinstance(method, HybridPointMethod) and method.model.fisheye_rule


def location_of(source_id: str) -> str:
    """The location of a fisheye image from its ``source/id`` (``<location>_<k>.png``, cubemap2fisheye)."""
    stem = re.sub(r"\.[A-Za-z]+$", "", str(source_id).replace("\\", "/").rsplit("/", 1)[-1])
    return re.sub(r"_\d+$", "", stem)


def _fmt_scale(s: float) -> str:
    return f"{float(s):g}"


# -- the methods and their variants ----------------------------------------------------------------


def base_specs(cfg: ProtocolConfig) -> list[MethodSpec]:
    specs = parse_methods(cfg.methods, cfg.checkpoint or None)
    for s in specs:
        if "fisheye_scale" in s.extra:
            raise InputError(f"--methods: {s.label}: the calibration chooses the scale; give the method without @S")
    return specs


def variants(spec: MethodSpec, cfg: ProtocolConfig) -> list[MethodSpec]:
    """The scale variants of a base method (``start@1``, ``start@1.5``, ...; ``sift@rect1``, ...)."""
    if "rect_scale" in spec.extra:
        b = spec.extra["base"]
        return [
            MethodSpec(f"{b}@rect{_fmt_scale(s)}", spec.kind, spec.checkpoint, {"rect_scale": s, "base": b})
            for s in cfg.rect_scales
        ]
    return [
        MethodSpec(
            f"{spec.label}@{_fmt_scale(s)}", spec.kind, spec.checkpoint, {"fisheye_scale": s, "base": spec.label}
        )
        for s in cfg.scales
    ]


def is_ours(spec: MethodSpec) -> bool:
    """A checkpoint of ours (the headline model, its seeds, ablation models), not a peer."""
    return METHOD_KINDS[spec.kind].takes_checkpoint


def _variant_spec(label: str, checkpoint: str | None) -> MethodSpec:
    return parse_methods(label, checkpoint)[0]


# -- scoring -------------------------------------------------------------------------------------------


def _keep(f: Features, threshold: float | None) -> Features:
    if threshold is None:
        return f
    m = f.scores >= threshold
    return Features(f.keypoints[m], f.scores[m], f.descriptors[m])


def _pair_rows(
    sample, set_name, f1, views, binary, points, eps, cfg, rotation: bool, camera, matcher=None
) -> list[dict]:
    """Per view of one sample and per point (label, threshold, max1, max2): the metrics row."""
    out = []
    sid = str(sample["source/id"])
    h, w = sample["perspective/image"].shape[1:3]
    sizes = ((sample["fisheye/image"].shape[1], sample["fisheye/image"].shape[0]), (w, h))
    for k, f2 in enumerate(views):
        K, H = sample["perspective/K"][k], sample["perspective/H"][k]
        to_p, to_f = view_mapping(camera, K, H, (w, h))
        group = axis_group(K, H, cfg.axis_edges)
        for label, th, m1, m2 in points:
            a, b = _keep(f1, th), _keep(f2, th)
            values, kept, matches, _ = metrics.pair_metrics(
                a.keypoints,
                a.scores,
                a.descriptors,
                b.keypoints,
                b.scores,
                b.descriptors,
                to_p,
                to_f,
                eps,
                binary,
                m1,
                m2,
                matcher=matcher,
                sizes=sizes,
            )
            img = f"{set_name}/{sid}"
            row = {"id": f"{img}#{k}", "point": label, "image": img, "location": location_of(sid), "view": k, **values}
            row["group"] = group
            if rotation:
                kp1 = a.keypoints[kept.idx1[matches[:, 0]]] if len(matches) else np.zeros((0, 2))
                kp2 = b.keypoints[kept.idx2[matches[:, 1]]] if len(matches) else np.zeros((0, 2))
                seed = int.from_bytes(hashlib.sha256(f"{cfg.seed}|{sid}|{k}".encode()).digest()[:4], "little")
                rot = pair_rotation(
                    kp1, kp2, camera, K, H, threshold_px=cfg.rotation_px, iterations=cfg.ransac_iterations, seed=seed
                )
                row.update(rot_err=float(rot["rot_err"]), rot_inliers=int(rot["rot_inliers"]))
            out.append(row)
    return out


def _build(specs: list[MethodSpec], cfg: ProtocolConfig) -> dict:
    built = {}
    for spec in specs:
        if spec.label not in built:
            built[spec.label] = build_method(spec, cfg.method)
    return built


def _base_key(spec: MethodSpec) -> tuple:
    """Variants with the same key see perspective images identically (only the fisheye path differs)."""
    return (spec.kind, spec.extra.get("base", spec.label), spec.checkpoint, spec.extra.get("rule"))


def _chunk_features(c, images, fisheye, cameras, caches, spec_of) -> dict:
    """Every variant's features of one chunk; the views are extracted once per base method and
    shared by its scale and rectified variants (each caches only its fisheye images)."""
    fish = [i for i, f in enumerate(fisheye) if f]
    shared: dict[tuple, list] = {}
    feats = {}
    for label, cache in caches.items():
        key = _base_key(spec_of[label])
        if key not in shared:
            feats[label] = shared[key] = cache.get(c, images, fisheye, cameras)
            continue
        got = cache.get(c, [images[i] for i in fish], [True] * len(fish), [cameras[i] for i in fish])
        full = list(shared[key])
        for j, i in enumerate(fish):
            full[i] = got[j]
        feats[label] = full
    return feats


def _run(set_dirs, out_dir: Path, cfg: ProtocolConfig, jobs: list[tuple[str, MethodSpec, list]], built, rotation: bool):
    """Extract (cached) and score every job (row label, variant spec, points) on every set; the rows.
    ``built``: variant label -> its Method."""
    eps = tuple(float(e) for e in cfg.eps)
    spec_of = {spec.label: spec for _, spec, _ in jobs}
    # every job's matcher, before any extraction (a method LightGlue has no weights for is refused here)
    matchers = {
        (name, spec.label): build_matcher(
            reference_matcher(cfg.matcher) if name == "__reference__" else cfg.matcher,
            built[spec.label],
            cfg.method.device,
        )
        for name, spec, _ in jobs
    }
    rows: list[dict] = []
    sets = [Path(d) for d in set_dirs]
    details = {label: m.describe() for label, m in built.items()}
    for set_dir in sets:
        ss = ShardSet(set_dir, kind="hybrid", max_open=1)
        n = len(ss) if cfg.limit <= 0 else min(cfg.limit, len(ss))
        if n == 0:
            raise InputError(f"{set_dir}: the set has no samples")
        digest = hashlib.sha256((set_dir / "index.json").read_bytes()).hexdigest()
        caches = {
            label: FeatureCache(out_dir / "features" / set_dir.name, m, digest, cfg.chunk) for label, m in built.items()
        }
        for c in caches.values():
            remove_temps(c.dir)
        bar = tqdm(total=n * len(built), desc=f"{set_dir.name}", unit="sample", disable=None)
        for c, start in enumerate(range(0, n, cfg.chunk)):
            samples = [ss.sample(i) for i in range(start, min(start + cfg.chunk, n))]
            images, fisheye, cameras = chunk_images(samples, camera_from_json)
            feats = _chunk_features(c, images, fisheye, cameras, caches, spec_of)
            bar.update(len(samples) * len(built))
            pos = 0
            for s in samples:
                nv = len(s["perspective/image"])
                for name, spec, points in jobs:
                    f, binary = feats[spec.label], built[spec.label].binary
                    views = f[pos + 1 : pos + 1 + nv]
                    mt = matchers[(name, spec.label)]
                    for r in _pair_rows(
                        s, set_dir.name, f[pos], views, binary, points, eps, cfg, rotation, cameras[pos], mt
                    ):
                        rows.append({"method": name, "variant": spec.label, "set": set_dir.name, **r})
                pos += 1 + nv
        bar.close()
        ss.close()
    return rows, details, sets


# -- step 1: calibration ----------------------------------------------------------------------------


def reference_matcher(matcher: str) -> str:
    """The matcher of the calibration's SIFT reference: the run's, except mnn under lightglue (no SIFT weights)."""
    return "mnn" if matcher == "lightglue" else matcher


def calibrate(set_dirs, out_dir: str | Path, cfg: ProtocolConfig | None = None) -> Path:
    """Choose every method's (scale, threshold) on ``set_dirs`` (validation); write ``calibration.json``."""
    cfg = validate(cfg or ProtocolConfig())
    out_dir = Path(out_dir)
    remove_temps(out_dir)
    m1, m2 = cfg.budget
    jobs = [("__reference__", _variant_spec(REFERENCE, None), [("none", None, m1, m2)])]
    bases = base_specs(cfg)
    built = _build([jobs[0][1]] + [v for spec in bases for v in variants(spec, cfg)], cfg)
    for spec in bases:
        for v in variants(spec, cfg):
            pts = [("none", None, m1, m2)] + [(f"t{t:g}", float(t), m1, m2) for t in built[v.label].threshold_grid]
            jobs.append((spec.label, v, pts))
    rows, details, sets = _run(set_dirs, out_dir, cfg, jobs, built, rotation=False)
    ref = [r for r in rows if r["method"] == "__reference__"]
    if not ref:
        raise InputError("calibration: no pairs")
    ref_correct = float(np.mean([r["correct@3"] for r in ref]))
    floor = cfg.min_correct_vs_sift * ref_correct
    chosen = {}
    for spec in bases:
        table = []
        for v in variants(spec, cfg):
            for point in sorted({r["point"] for r in rows if r["variant"] == v.label and r["method"] == spec.label}):
                sel = [r for r in rows if r["method"] == spec.label and r["variant"] == v.label and r["point"] == point]
                agg = metrics.aggregate(sel, (3.0,))
                table.append(
                    {
                        "variant": v.label,
                        "scale": v.extra.get("rect_scale", v.extra.get("fisheye_scale")),
                        "threshold": None if point == "none" else float(point[1:]),
                        "mms@3": agg["mms@3"],
                        "correct@3": float(np.mean([r["correct@3"] for r in sel])),
                        "matches": agg["matches"],
                        "n1": float(np.mean([r["n1"] for r in sel])),
                        "n2": float(np.mean([r["n2"] for r in sel])),
                    }
                )
        best = choose(table, floor)
        chosen[spec.label] = {
            "spec": spec_text(spec),
            "variant": best["variant"],
            "scale": best["scale"],
            "rect": "rect_scale" in spec.extra,
            "threshold": best["threshold"],
            "qualified": best["correct@3"] >= floor,
            "mms@3": best["mms@3"],
            "correct@3": best["correct@3"],
            "table": table,
        }
    result = {
        "kind": "hybridpoint-calibration",
        "rule": (
            f"highest MMS@3 among the (scale, threshold) points with correct@3 per pair >= "
            f"{cfg.min_correct_vs_sift:g} x SIFT's at scale 1 on the same pairs; the most correct@3 if none qualifies; "
            "ties: the smaller scale, then the higher threshold"
        ),
        "reference": {
            "variant": REFERENCE,
            "matcher": reference_matcher(cfg.matcher),
            "correct@3": ref_correct,
            "floor": floor,
        },
        "matcher": cfg.matcher,
        "sets": [str(s) for s in sets],
        "sets_index_sha256": {s.name: hashlib.sha256((s / "index.json").read_bytes()).hexdigest() for s in sets},
        "pairs": len(ref),
        "locations": sorted({r["location"] for r in ref}),
        "config": to_dict(cfg),
        "methods": chosen,
        "method_details": {k: v for k, v in details.items()},
    }
    path = out_dir / "calibration.json"
    write_json_atomic(path, _json_safe(result))
    return path


def choose(table: list[dict], floor: float) -> dict:
    """The calibration rule on one method's table (see the module docstring)."""
    ok = [r for r in table if r["correct@3"] >= floor]
    if ok:
        return max(ok, key=_rank)
    return max(table, key=lambda r: (r["correct@3"], -(r["scale"] or 0.0)))


def _rank(r: dict) -> tuple:
    return (r["mms@3"] or 0.0, -(r["scale"] or 0.0), r["threshold"] if r["threshold"] is not None else -1.0)


def spec_text(spec: MethodSpec) -> str:
    """The ``--methods`` entry that rebuilds ``spec``."""
    return f"{spec.label}={spec.checkpoint}" if spec.checkpoint and spec.kind == "ours" else spec.label


# -- step 2: the test evaluation ---------------------------------------------------------------------


def evaluate(set_dirs, out_dir: str | Path, calibration: str | Path, cfg: ProtocolConfig | None = None) -> Path:
    """Every method of ``cfg.methods`` at its point from ``calibration`` (and at fixed counts) on
    ``set_dirs`` (test); writes results.json, summary.json and report.md; returns summary.json."""
    cfg = validate(cfg or ProtocolConfig())
    out_dir = Path(out_dir)
    remove_temps(out_dir)
    cal = read_json(calibration)
    if not isinstance(cal, dict) or cal.get("kind") != "hybridpoint-calibration":
        raise InputError(f"{calibration}: not a calibration.json of hybrid-eval --calibrate")
    m1, m2 = cfg.budget
    jobs, kinds = [], {}
    for spec in base_specs(cfg):
        c = cal["methods"].get(spec.label)
        if c is None:
            raise InputError(
                f"{calibration}: method {spec.label} was not calibrated (calibrate it on validation first)"
            )
        v = next(x for x in variants(spec, cfg) if x.label == c["variant"]) if c["variant"] else None
        if v is None:
            raise InputError(f"{calibration}: {spec.label}: variant {c['variant']} is not in this run's scale grid")
        pts = [("cal", c["threshold"], m1, m2)] + [(f"k{a}", None, a, b) for a, b in cfg.counts]
        jobs.append((spec.label, v, pts))
        kinds[spec.label] = "ours" if is_ours(spec) else "peer"
    built = _build([j[1] for j in jobs], cfg)
    for tok in (t.strip() for t in cfg.extra.split(",")):
        if tok:
            label, _, th = tok.rpartition(":")
            try:
                t, scale = float(th), float(label.partition("@")[2])
            except ValueError:
                raise InputError(
                    f"--extra: bad entry {tok!r} (expected METHOD@SCALE:THRESHOLD, e.g. ours@2:0.15)"
                ) from None
            known = {b.label: b for b in base_specs(cfg)}
            b = known.get(label.partition("@")[0])
            if b is None:
                raise InputError(f"--extra: {tok}: expected METHOD@SCALE:T with METHOD one of --methods")
            spec = MethodSpec(label, b.kind, b.checkpoint, {"fisheye_scale": scale, "base": b.label})
            name, method = f"{label} t{t:g}", None
            if spec.kind in ("ours", "start") and "rect_scale" not in spec.extra:
                # the checkpoint's own rule: extracted at its detection threshold, no floor, no score filter
                method = build_method(spec, dataclasses.replace(cfg.method, detect_floor=False))
                if _has_fisheye_rule(method):
                    method.model.configure(threshold=t, min_score=0.0)
            if method is None or not _has_fisheye_rule(method):
                raise InputError(f"--extra: {tok}: only an aliked-family checkpoint (or start) takes a rule VARIANT:T")
            spec = MethodSpec(f"{spec.label}:rule{t:g}", spec.kind, spec.checkpoint, {**spec.extra, "rule": t})
            method.name = spec.label
            built[spec.label] = method
            jobs.append((name, spec, [("cal", None, m1, m2)]))
            kinds[name] = "ours" if is_ours(spec) else "peer"
    rows, details, sets = _run(set_dirs, out_dir, cfg, jobs, built, rotation=True)
    eps = tuple(float(e) for e in cfg.eps)
    summary = summarise(rows, kinds, cfg, eps)
    summary["calibration"] = {
        "file": str(calibration),
        "sha256": hashlib.sha256(Path(calibration).read_bytes()).hexdigest(),
        "sets": cal["sets"],
        "locations": cal.get("locations"),
        "pairs": cal["pairs"],
        "rule": cal["rule"],
        "reference": cal["reference"],
        "chosen": {
            k: {x: v[x] for x in ("variant", "scale", "threshold", "qualified", "mms@3", "correct@3")}
            for k, v in cal["methods"].items()
        },
    }
    summary["sets"] = {s.name: hashlib.sha256((s / "index.json").read_bytes()).hexdigest() for s in sets}
    summary["checkpoints"] = {
        details[spec.label].get("checkpoint", ""): details[spec.label]["sha256"]
        for _, spec, _ in jobs
        if "sha256" in details[spec.label]
    }
    summary["method_details"] = details
    summary["matcher"] = cfg.matcher
    summary["calibration"]["matcher"] = cal.get("matcher", "mnn")  # a calibration made before --matcher: mnn
    summary["config"] = to_dict(cfg)
    write_json_atomic(out_dir / "results.json", _json_safe({"matcher": cfg.matcher, "pairs": rows}))
    path = out_dir / "summary.json"
    write_json_atomic(path, _json_safe(summary))
    report = render_summary(_json_safe(summary))
    write_text_atomic(out_dir / "report.md", report)
    return path


# -- the summary ----------------------------------------------------------------------------------------


def pair_auc(err: np.ndarray, t: float) -> np.ndarray:
    """Each pair's share of the rotation AUC at ``t`` degrees: max(0, 1 - err / t) (inf: 0); their
    mean is the area under the cumulative error curve up to t, divided by t."""
    e = np.where(np.isfinite(err), err, np.inf)
    return np.clip(1.0 - e / t, 0.0, 1.0)


def aggregate(rows: list[dict], eps) -> dict:
    a = metrics.aggregate(rows, eps)
    for key in ("n1", "n2", *(f"correct@{metrics.format_eps(e)}" for e in eps)):
        a[key] = float(np.mean([r[key] for r in rows])) if rows else None
    if rows and "rot_err" in rows[0]:
        err = np.array([r["rot_err"] if r["rot_err"] is not None else np.inf for r in rows], np.float64)
        a["rot_median_deg"] = float(np.median(err))
        for t in ROT_AUC:
            a[f"rot_auc@{t:g}"] = float(pair_auc(err, t).mean())
    return a


def bootstrap(a: list[dict], b: list[dict], unit: str, value, n: int, seed: int) -> dict:
    """95% percentile interval of mean(value(a)) - mean(value(b)) and of their ratio, resampling
    ``unit`` (a row key: location, image) with replacement; a and b are rows of the same pairs."""
    ids = sorted({r["id"] for r in a} & {r["id"] for r in b})
    va = {r["id"]: value(r) for r in a}
    vb = {r["id"]: value(r) for r in b}
    units = {r["id"]: r[unit] for r in a}
    names = sorted({units[i] for i in ids})
    idx = {u: j for j, u in enumerate(names)}
    sa, sb, cnt = np.zeros(len(names)), np.zeros(len(names)), np.zeros(len(names))
    for i in ids:
        j = idx[units[i]]
        sa[j] += va[i]
        sb[j] += vb[i]
        cnt[j] += 1
    rng = np.random.default_rng([seed, len(names), 18])
    draws = rng.integers(0, len(names), size=(n, len(names)))
    w = np.stack([np.bincount(d, minlength=len(names)) for d in draws]).astype(np.float64)
    ma, mb = (w @ sa) / (w @ cnt), (w @ sb) / (w @ cnt)
    diff, ratio = ma - mb, ma / np.where(mb > 0, mb, np.nan)
    point_a, point_b = sa.sum() / cnt.sum(), sb.sum() / cnt.sum()
    return {
        "unit": unit,
        "units": len(names),
        "pairs": len(ids),
        "diff": float(point_a - point_b),
        "diff_ci95": [float(np.percentile(diff, 2.5)), float(np.percentile(diff, 97.5))],
        "ratio": float(point_a / point_b) if point_b > 0 else None,
        "ratio_ci95": [float(np.nanpercentile(ratio, 2.5)), float(np.nanpercentile(ratio, 97.5))],
    }


def _values():
    return {
        "mms@3": lambda r: metrics.failure_is_zero(r["mms@3"]),
        "correct@3": lambda r: r["correct@3"],
        "rot_auc@0.5": lambda r: float(pair_auc(np.array([r["rot_err"]], np.float64), 0.5)[0]),
    }


def summarise(rows: list[dict], kinds: dict, cfg: ProtocolConfig, eps) -> dict:
    methods = list(dict.fromkeys(r["method"] for r in rows))
    by: dict[tuple, list] = {}
    for r in rows:
        by.setdefault((r["method"], r["point"]), []).append(r)
    points = list(dict.fromkeys(r["point"] for r in rows))
    out: dict = {"kind": "hybridpoint-results", "methods": methods, "roles": kinds, "points": points, "all": {}}
    for (m, p), rs in by.items():
        out["all"].setdefault(m, {})[p] = aggregate(rs, eps)
        out["all"][m][p]["variant"] = rs[0]["variant"]
    cal = {m: by[(m, "cal")] for m in methods if (m, "cal") in by}
    for key in ("location", "set", "group"):
        names = sorted({r[key] for r in rows if r[key] is not None}, key=_group_order if key == "group" else None)
        out[f"by_{key}"] = {
            n: {
                m: aggregate([r for r in rs if r[key] == n], eps)
                for m, rs in cal.items()
                if any(r[key] == n for r in rs)
            }
            for n in names
        }
    out["pairs"] = len(next(iter(cal.values()))) if cal else 0
    out["locations"] = sorted({r["location"] for r in rows})
    out["images"] = len({(r["set"], r["image"]) for r in rows})
    peers = [m for m in cal if kinds.get(m) == "peer"]
    if cfg.ours in cal and peers:
        best = max(peers, key=lambda m: out["all"][m]["cal"]["mms@3"] or 0.0)
        ours_rows, peer_rows = cal[cfg.ours], cal[best]
        head = {
            "ours": cfg.ours,
            "best_peer": best,
            "ours_mms@3": out["all"][cfg.ours]["cal"]["mms@3"],
            "best_peer_mms@3": out["all"][best]["cal"]["mms@3"],
            "intervals": {},
        }
        for name, fn in _values().items():
            head["intervals"][name] = {
                u: bootstrap(ours_rows, peer_rows, u, fn, cfg.bootstrap, cfg.seed) for u in ("location", "image")
            }
        head["ratio"] = head["intervals"]["mms@3"]["location"]["ratio"]
        seeds = seed_headline(cal, cfg, best)
        if seeds:
            head["seeds"] = seeds
        out["headline"] = head
    out["seeds"] = seed_groups(out["all"])
    if cfg.compare:
        out["comparison"] = compare_arms(cal, cfg)
    return out


def arm_members(cal: dict, name: str) -> list[str]:
    """The methods of arm ``name``: the method itself, or its seeds ``name-sN``."""
    return [m for m in cal if m == name or re.fullmatch(rf"{re.escape(name)}-s\d+", m)]


def compare_arms(cal: dict, cfg: ProtocolConfig) -> dict:
    """``cfg.compare`` "A,B": per pair, each arm's value averaged over its seeds; the difference
    A - B with 95% bootstrap intervals over locations and fisheye images, over every pair and
    per view-angle group (the pairs of a group are resampled by the same units)."""
    names = compare_names(cfg.compare)
    arms = {}
    for n in names:
        ms = arm_members(cal, n)
        if not ms:
            raise InputError(f"--compare: {n}: no method or seed group (labels {n}-sN) among {', '.join(cal)}")
        arms[n] = ms
    values = _values()

    def averaged(ms: list[str]) -> list[dict]:
        by_id: dict[str, list[dict]] = {}
        for m in ms:
            for r in cal[m]:
                by_id.setdefault(r["id"], []).append(r)
        rows = []
        for rs in by_id.values():
            if len(rs) == len(ms):  # pairs every seed has
                row = {k: rs[0][k] for k in ("id", "location", "image", "group")}
                row.update({k: float(np.mean([fn(r) for r in rs])) for k, fn in values.items()})
                rows.append(row)
        return rows

    a, b = averaged(arms[names[0]]), averaged(arms[names[1]])
    groups = sorted({r["group"] for r in a if r["group"] is not None}, key=_group_order)
    out = {"a": names[0], "b": names[1], "members": arms, "all": {}, "by_group": {}}
    for scope, keep in [("all", None), *((g, g) for g in groups)]:
        ra = [r for r in a if keep is None or r["group"] == keep]
        rb = [r for r in b if keep is None or r["group"] == keep]
        entry = {
            k: {
                "a": float(np.mean([r[k] for r in ra])) if ra else None,
                "b": float(np.mean([r[k] for r in rb])) if rb else None,
                **{
                    u: bootstrap(ra, rb, u, lambda r, k=k: r[k], cfg.bootstrap, cfg.seed) for u in ("location", "image")
                },
            }
            for k in values
        }
        if scope == "all":
            out["all"] = entry
        else:
            out["by_group"][scope] = entry
    return out


def seed_headline(cal: dict, cfg: ProtocolConfig, best: str) -> dict | None:
    """When ``cfg.ours`` is one seed of a group (``NAME-sN`` beside other ``NAME-sM``): the whole
    group against the best peer, each pair's value averaged over the seeds, with the intervals
    of ``compare_arms`` (so the headline is not one seed's luck). None otherwise."""
    g = re.match(r"^(.+)-s\d+$", cfg.ours)
    if not g or len(arm_members(cal, g.group(1))) < 2:
        return None
    return compare_arms(cal, dataclasses.replace(cfg, compare=f"{g.group(1)},{best}"))


def seed_groups(all_: dict) -> dict:
    """Methods labelled ``NAME-sN`` (one per training seed): mean and spread (sample std) at ``cal``."""
    groups: dict[str, list[str]] = {}
    for m in all_:
        g = re.match(r"^(.+)-s(\d+)$", m)
        if g and "cal" in all_[m]:
            groups.setdefault(g.group(1), []).append(m)
    out = {}
    for name, ms in groups.items():
        entry = {"members": ms}
        for key in ("mms@3", "correct@3", "rot_auc@0.5"):
            v = np.array([all_[m]["cal"].get(key) or 0.0 for m in ms], np.float64)
            entry[key] = {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0}
        out[name] = entry
    return out
