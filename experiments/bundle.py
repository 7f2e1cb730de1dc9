"""Result bundles: one small, reviewable folder per finished table, `results/<table_id>/`.

`write_bundle` decides the table's claims (`experiments.claims`, `wpjax.stats.decide`) from the
per-rollout outcomes of a finished run and writes:

    table.md        the results table (mean ± std over seeds, the paper's numbers as reference
                    rows) and the decisions table (A - B, 95% CI, verdict, the paper's A and B)
    per_seed.json   per-seed metrics, the per-rollout outcomes the decisions used (when they
                    fit in `MAX_OUTCOME_BYTES`, else per-seed summaries only), the bootstrap's
                    key and settings (so `recompute_decisions` gives the same numbers), curves
    curves.png      learning curves per metric: mean over seeds, band min..max over seeds
    rollout.gif     one rollout, copied from the run (optional)
    manifest.json   table id, title, command, commit, device, date, preset, budget label,
                    claims with their verdicts, file sizes

A bundle over `MAX_BUNDLE_BYTES` is refused (ValueError) and nothing is left behind; a
bundle replaces an older one of the same id only once it is complete. Outcome values are
stored and decided at float32 precision, written in their shortest form, so the JSON is small
and recomputing from it is exact. `python -m experiments.report` turns the bundles into
RESULTS.md.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from experiments import claims as C
from experiments import plots
from wpjax import stats

SCHEMA = 1
MAX_BUNDLE_BYTES = 2_000_000
"""Largest bundle (all files together) that `write_bundle` writes."""
MAX_OUTCOME_BYTES = 1_000_000
"""Largest JSON text of the per-rollout outcomes kept in per_seed.json (else summaries)."""
TABLE_FILE, PER_SEED_FILE, CURVES_FILE, GIF_FILE, MANIFEST_FILE = (
    "table.md", "per_seed.json", "curves.png", "rollout.gif", "manifest.json")
_TABLE_ID = re.compile(r"^[a-z0-9][a-z0-9_-]*$")
_DIGITS = 3


# ----------------------------------------------------------------------------- inputs


def _statistic(metric: str) -> str:
    return C.statistic_of(metric) if metric in C.METRICS else "mean"


def _canonical(name: str, x: Any, statistic: str) -> np.ndarray:
    """(n_seeds, n_rollouts) -> float64 of float32 values in shortest form, or int codes."""
    a = np.asarray(x)
    if a.ndim != 2 or 0 in a.shape:
        raise ValueError(f"{name} must have shape (n_seeds, n_rollouts), got {a.shape}")
    if statistic == "entropy":
        if not np.issubdtype(a.dtype, np.integer):
            raise TypeError(f"{name} must hold integer category codes, got dtype {a.dtype}")
        return a.astype(np.int64)
    f = np.asarray(a, np.float64)
    if not np.isfinite(f).all():
        raise ValueError(f"{name} contains non-finite values")
    return _short(f)


def _check_outcomes(outcomes: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    if not outcomes:
        raise ValueError("outcomes must hold at least one method: {method: {metric: "
                         "(n_seeds, n_rollouts)}}")
    out: dict[str, dict[str, np.ndarray]] = {}
    for m, per in outcomes.items():
        if not per:
            raise ValueError(f"outcomes[{m!r}] holds no metric")
        out[m] = {k: _canonical(f"outcomes[{m!r}][{k!r}]", v, _statistic(k))
                  for k, v in per.items()}
        seeds = {k: v.shape[0] for k, v in out[m].items()}
        if len(set(seeds.values())) != 1:
            raise ValueError(f"outcomes[{m!r}]: every metric needs the same seeds, got {seeds}")
    return out


def _check_curves(curves: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> dict:
    out: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    for metric, per in curves.items():
        out[metric] = {}
        for m, c in per.items():
            where = f"curves[{metric!r}][{m!r}]"
            if not isinstance(c, Mapping) or set(c) != {"steps", "values"}:
                raise ValueError(f"{where} must be {{'steps': (K,), 'values': (n_seeds, K)}}")
            steps = np.asarray(c["steps"], np.int64)
            values = np.asarray(c["values"], np.float64)
            if steps.ndim != 1 or steps.size == 0 or (np.diff(steps) <= 0).any():
                raise ValueError(f"{where}['steps'] must be (K,) increasing, K >= 1")
            if values.ndim != 2 or values.shape[1] != steps.size:
                raise ValueError(f"{where}['values'] must have shape (n_seeds, {steps.size}), "
                                 f"got {values.shape}")
            if not np.isfinite(values).all():
                raise ValueError(f"{where}['values'] contains non-finite values")
            out[metric][m] = {"steps": steps, "values": values}
    return out


def _claim_key(key: jax.Array, claim_id: str) -> jax.Array:
    """Each claim's own key, independent of the order of the claims."""
    return jax.random.fold_in(key, zlib.crc32(claim_id.encode()))


def _key_data(key: jax.Array) -> list[int]:
    try:
        return [int(v) for v in np.asarray(jax.random.key_data(key), np.uint32).ravel()]
    except (TypeError, ValueError) as e:
        raise TypeError(f"key must be a jax PRNG key, got {type(key).__name__}") from e


def decide_claims(
    claims: Sequence[C.Claim],
    outcomes: Mapping[str, Mapping[str, np.ndarray]],
    *,
    key: jax.Array,
    shared_starts: bool,
    n_boot: int = 2000,
    confidence: float = 0.95,
) -> list[stats.Decision]:
    """One `wpjax.stats.Decision` per claim from outcomes {method: {metric: (S, R)}}.

    Claim i is decided with `fold_in(key, crc32(claim_id))`, so a claim's numbers do not
    depend on which other claims are decided with it.
    """
    out = []
    for c in claims:
        for m in (c.method_a, c.method_b):
            if m not in outcomes or c.metric not in outcomes[m]:
                raise ValueError(f"claim {c.claim_id}: outcomes[{m!r}][{c.metric!r}] is missing "
                                 f"(methods: {sorted(outcomes)}); pass it or leave the claim out "
                                 "(claims.claims_for(experiment, methods))")
        out.append(stats.decide(
            outcomes[c.method_a][c.metric], outcomes[c.method_b][c.metric], kind=c.kind,
            margin=c.margin, key=_claim_key(key, c.claim_id), n_boot=n_boot,
            confidence=confidence, shared_starts=shared_starts, statistic=c.statistic))
    return out


def _references(claims: Sequence[C.Claim]) -> dict[tuple[str, str], C.PaperValue]:
    refs: dict[tuple[str, str], C.PaperValue] = {}
    for c in claims:
        for m, v in ((c.method_a, c.paper_a), (c.method_b, c.paper_b)):
            if refs.setdefault((m, c.metric), v) != v:
                raise ValueError(f"claims disagree on the paper's {m} {c.metric}")
    return refs


# ----------------------------------------------------------------------------- rendering


def format_number(x: float, signed: bool = False) -> str:
    """3 decimals with a true minus sign ('−0.012'; '+0.012' when `signed`)."""
    s = f"{x:+.{_DIGITS}f}" if signed else f"{x:.{_DIGITS}f}"
    return s.replace("-", "−")


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    return lines + ["| " + " | ".join(r) + " |" for r in rows]


def _rollouts_line(outcomes: Mapping[str, Mapping[str, np.ndarray]]) -> str:
    """E.g. '1000 (score, success); 50 (protocol_score, protocol_success)'."""
    by_count: dict[int, list[str]] = {}
    for per in outcomes.values():
        for k, v in per.items():
            ks = by_count.setdefault(int(v.shape[1]), [])
            if k not in ks:
                ks.append(k)
    return "; ".join(f"{n} ({', '.join(ks)})" for n, ks in by_count.items())


def render_table_md(
    *,
    title: str,
    experiment: str,
    preset: str,
    budget: str,
    notes: Sequence[str],
    method_names: Mapping[str, str],
    metrics: Sequence[str],
    per_seed: Mapping[str, Mapping[str, np.ndarray]],
    outcomes: Mapping[str, Mapping[str, np.ndarray]],
    claims: Sequence[C.Claim],
    decisions: Sequence[stats.Decision],
    shared_starts: bool,
    n_boot: int,
    confidence: float,
) -> str:
    """table.md: title, what the numbers are, the results table and the decisions table."""
    name = lambda m: method_names.get(m, m)  # noqa: E731
    lines = [f"# {title}", "", C.REFERENCE_NOTES[experiment], ""]
    lines += [*notes, ""] if notes else []
    lines += [f"Preset `{preset}`; budget: {budget}.", "", "## Results", ""]
    lines += [f"Mean ± std (ddof 1) over seeds of each seed's value; entropy in bits. "
              f"Rollouts per seed: {_rollouts_line(outcomes)}.", ""]
    refs = _references(claims)
    rows = []
    for m, per in per_seed.items():
        n = len(next(iter(per.values())))
        rows.append([name(m), str(n)] + [
            stats.format_mean_std(*(float(v) for v in stats.mean_std(per[k])), digits=_DIGITS)
            if k in per else "–" for k in metrics])
    for m in per_seed:
        if any((m, k) in refs for k in metrics):
            rows.append([f"{name(m)} [paper, reference]", "3"] + [
                refs[(m, k)].format(_DIGITS) if (m, k) in refs else "–" for k in metrics])
    lines += _md_table(["method", "seeds", *metrics], rows)
    if not claims:
        return "\n".join(lines) + "\n"
    pct = f"{100 * confidence:g}%"
    starts = ("starts shared by both methods resampled jointly" if shared_starts
              else "rollouts resampled independently per method and seed")
    lines += ["", "## Decisions", "",
              f"A − B: difference of the methods' means over seeds and rollouts (entropy: of "
              f"the mean per-seed entropy), with a {pct} percentile bootstrap CI ({n_boot} "
              f"replicates; seeds resampled per method, {starts}; wpjax.stats.decide).", ""]
    rows = []
    for c, d in zip(claims, decisions):
        f = format_number
        rows.append([c.text(method_names), c.paper_table, f(d.stat_a), f(d.stat_b),
                     f(d.difference, signed=True), f"[{f(d.lo)}, {f(d.hi)}]", d.verdict,
                     c.paper_a.format(_DIGITS), c.paper_b.format(_DIGITS)])
    lines += _md_table(["claim", "paper", "A (ours)", "B (ours)", "A − B", f"{pct} CI",
                        "verdict", "A (paper, reference)", "B (paper, reference)"], rows)
    lines += ["", "Verdicts: a claim A > B is reproduced when the whole CI is above 0 and "
              "refuted when the whole CI is below 0; A ≥ B with margin m (A not worse than B "
              "by m or more) is reproduced when the CI's low end is above −m and refuted when "
              "its high end is below −m; otherwise (the CI contains the threshold) it is not "
              "decided at this budget. Each claim is decided at its own level (no correction "
              "for the number of claims)."]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- JSON


def _short(a: Any) -> np.ndarray:
    """Float values at float32 precision in shortest form (per-seed summaries, curves)."""
    f = np.asarray(a, np.float64)
    return np.asarray([float(str(v)) for v in f.astype(np.float32).ravel()]).reshape(f.shape)


def _json_list(a: np.ndarray) -> Any:
    """Array -> nested lists; whole-number floats as ints (0/1 outcomes stay short)."""
    if np.issubdtype(a.dtype, np.floating) and (a == np.round(a)).all() and (
            np.abs(a) < 2**53).all():
        return a.astype(np.int64).tolist()
    return a.tolist()


def _dump(obj: Any, indent: str = "") -> str:
    """JSON with one key per line and each list of numbers on one line (reviewable diffs)."""
    inner = indent + " "
    if isinstance(obj, Mapping) and obj:
        items = [f"{inner}{json.dumps(str(k), ensure_ascii=False)}: {_dump(v, inner)}"
                 for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + indent + "}"
    if isinstance(obj, list) and obj and isinstance(obj[0], list | Mapping):
        return "[\n" + ",\n".join(inner + _dump(v, inner) for v in obj) + "\n" + indent + "]"
    return json.dumps(obj, ensure_ascii=False)


def _dir_bytes(path: Path) -> dict[str, int]:
    return {p.name: p.stat().st_size for p in sorted(path.iterdir()) if p.is_file()}


def write_bundle(
    results_dir: str | os.PathLike,
    *,
    table_id: str,
    title: str,
    experiment: str,
    claims: Sequence[C.Claim],
    outcomes: Mapping[str, Mapping[str, Any]],
    method_names: Mapping[str, str],
    key: jax.Array,
    shared_starts: bool,
    command: str,
    commit: str,
    device: str,
    date: str,
    preset: str,
    budget: str,
    metrics: Sequence[str] | None = None,
    per_seed: Mapping[str, Mapping[str, Any]] | None = None,
    curves: Mapping[str, Mapping[str, Mapping[str, Any]]] | None = None,
    gif: str | os.PathLike | None = None,
    notes: Sequence[str] = (),
    n_boot: int = 2000,
    confidence: float = 0.95,
    max_bytes: int = MAX_BUNDLE_BYTES,
) -> Path:
    """Decide `claims` and write the bundle `results_dir/<table_id>/`; returns its path.

    outcomes: {method: {metric: (n_seeds, n_rollouts)}} per-rollout outcomes (metric keys of
      `claims.METRICS`; 'entropy_bits' as int codes; `claims.pusht_outcomes` /
      `claims.kitchen_outcomes` build them); every method of the table, also those in no
      claim. The results table shows each seed's mean (entropy) per metric.
    per_seed: optional extra per-seed metrics {method: {metric: (n_seeds,)}} for the results
      table (e.g. the number of distinct task orders), not decided.
    metrics: the results table's columns (default: every metric, in first-seen order).
    curves: {metric: {method: {'steps': (K,), 'values': (n_seeds, K)}}} -> curves.png.
    gif: path of one rollout GIF written by the run -> rollout.gif.
    shared_starts: True when rollout j of every seed of every method started from the same
      state (Push-T's evaluation); False when starts differ between seeds (the kitchen's).
    command, commit, device, date, preset, budget: how the run was made, e.g. budget "gpu
      preset: 20k steps, 3 seeds, 1000+50 rollouts per seed; reduced budget".
    key: the bootstrap's key (each claim folds in its id); stored in per_seed.json.
    """
    if not isinstance(table_id, str) or not _TABLE_ID.match(table_id):
        raise ValueError(f"table_id must match {_TABLE_ID.pattern} (a folder name), "
                         f"got {table_id!r}")
    for arg, v in (("title", title), ("command", command), ("commit", commit),
                   ("device", device), ("date", date), ("preset", preset), ("budget", budget)):
        if not isinstance(v, str) or not v.strip():
            raise ValueError(f"{arg} must be a non-empty string, got {v!r}")
    if experiment not in C.REFERENCE_NOTES:
        raise ValueError(f"experiment must be one of {sorted(C.REFERENCE_NOTES)}, "
                         f"got {experiment!r}")
    if not isinstance(shared_starts, bool | np.bool_):
        raise TypeError(f"shared_starts must be a bool, got {type(shared_starts).__name__}")
    shared_starts = bool(shared_starts)
    wrong = [c.claim_id for c in claims if c.experiment != experiment]
    if wrong:
        raise ValueError(f"claims {wrong} belong to another experiment than {experiment!r}")
    key_data = _key_data(key)
    data = _check_outcomes(outcomes)
    curve_data = _check_curves(curves) if curves else {}
    gif_path = None if gif is None else Path(gif)
    if gif_path is not None:
        if not gif_path.is_file():
            raise FileNotFoundError(f"gif: no file {gif_path}")
        if gif_path.read_bytes()[:6] not in (b"GIF87a", b"GIF89a"):
            raise ValueError(f"gif: {gif_path} is not a GIF file")

    decisions = decide_claims(claims, data, key=key, shared_starts=shared_starts,
                              n_boot=n_boot, confidence=confidence)
    seeds_tab: dict[str, dict[str, np.ndarray]] = {}
    for m, per in data.items():
        seeds_tab[m] = {k: stats.per_seed_statistic(v, statistic=_statistic(k))
                        for k, v in per.items()}
        for k, v in (per_seed or {}).get(m, {}).items():
            if k in seeds_tab[m]:
                raise ValueError(f"per_seed[{m!r}][{k!r}] is also an outcome metric")
            arr = np.asarray(v, np.float64)
            if arr.shape != (next(iter(per.values())).shape[0],):
                raise ValueError(f"per_seed[{m!r}][{k!r}] must have shape (n_seeds,), "
                                 f"got {arr.shape}")
            seeds_tab[m][k] = arr
    unknown = set(per_seed or {}) - set(data)
    if unknown:
        raise ValueError(f"per_seed has methods {sorted(unknown)} that outcomes lacks")
    all_metrics = list(dict.fromkeys(k for per in seeds_tab.values() for k in per))
    cols = list(metrics) if metrics is not None else all_metrics
    missing = [k for k in cols if k not in all_metrics]
    if missing:
        raise ValueError(f"metrics {missing} are in no method's outcomes or per_seed")

    table_md = render_table_md(
        title=title, experiment=experiment, preset=preset, budget=budget, notes=notes,
        method_names=method_names, metrics=cols, per_seed=seeds_tab, outcomes=data,
        claims=claims, decisions=decisions, shared_starts=shared_starts, n_boot=n_boot,
        confidence=confidence)
    outcome_json = {m: {k: _json_list(v) for k, v in per.items()} for m, per in data.items()}
    outcome_bytes = len(json.dumps(outcome_json))
    per_seed_doc: dict[str, Any] = {
        "schema": SCHEMA, "table_id": table_id,
        "bootstrap": {"key_data": key_data, "n_boot": n_boot, "confidence": confidence,
                      "shared_starts": shared_starts},
        "methods": {m: {"name": method_names.get(m, m),
                        "n_seeds": int(next(iter(data[m].values())).shape[0]),
                        "per_seed": {k: _json_list(_short(v))
                                     for k, v in seeds_tab[m].items()}}
                    for m in data},
        "curves": {metric: {m: {"steps": c["steps"].tolist(),
                                "values": _json_list(_short(c["values"]))}
                            for m, c in per.items()}
                   for metric, per in curve_data.items()},
    }
    if outcome_bytes <= MAX_OUTCOME_BYTES:
        per_seed_doc["outcomes"] = outcome_json
    else:
        per_seed_doc["outcomes_omitted"] = (
            f"the per-rollout outcomes take {outcome_bytes} bytes of JSON, over "
            f"{MAX_OUTCOME_BYTES}: per-seed values only; the decisions cannot be recomputed")

    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    final = results_dir / table_id
    tmp = results_dir / f".{table_id}.partial"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        (tmp / TABLE_FILE).write_text(table_md, encoding="utf-8")
        (tmp / PER_SEED_FILE).write_text(_dump(per_seed_doc) + "\n", encoding="utf-8")
        if curve_data:
            plots.plot_learning_curves(curve_data, tmp / CURVES_FILE, title=title,
                                       names=method_names)
        if gif_path is not None:
            shutil.copyfile(gif_path, tmp / GIF_FILE)
        manifest = {
            "schema": SCHEMA, "table_id": table_id, "title": title, "experiment": experiment,
            "paper_tables": sorted({c.paper_table for c in claims}),
            "command": command, "commit": commit, "device": device, "date": date,
            "preset": preset, "budget": budget,
            "methods": {m: method_names.get(m, m) for m in data},
            "references_only": C.REFERENCE_NOTES[experiment],
            "recomputable": "outcomes" in per_seed_doc,
            "claims": [{
                "claim_id": c.claim_id, "paper_table": c.paper_table,
                "text": c.text(method_names), "metric": c.metric, "method_a": c.method_a,
                "method_b": c.method_b, "kind": c.kind, "margin": c.margin,
                "difference": d.difference, "lo": d.lo, "hi": d.hi,
                "confidence": d.confidence, "verdict": d.verdict, "stat_a": d.stat_a,
                "stat_b": d.stat_b, "n_boot": d.n_boot, "n_shared": d.n_shared,
                "paper_a": {"mean": c.paper_a.mean, "std": c.paper_a.std},
                "paper_b": {"mean": c.paper_b.mean, "std": c.paper_b.std},
            } for c, d in zip(claims, decisions)],
            "verdict_counts": {v: sum(d.verdict == v for d in decisions)
                               for v in stats.VERDICTS},
            "files": _dir_bytes(tmp),
        }
        (tmp / MANIFEST_FILE).write_text(_dump(manifest) + "\n", encoding="utf-8")
        sizes = _dir_bytes(tmp)
        total = sum(sizes.values())
        if total > max_bytes:
            big = ", ".join(f"{k} {v}" for k, v in sorted(sizes.items(), key=lambda kv: -kv[1]))
            raise ValueError(
                f"bundle {table_id!r} would take {total} bytes, over the limit of {max_bytes} "
                f"({big}): record a shorter or smaller GIF, fewer curve points or fewer "
                "rollouts")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    return final


def read_manifest(bundle_dir: str | os.PathLike) -> dict[str, Any]:
    """A bundle's manifest.json, checked for the keys the report needs."""
    path = Path(bundle_dir) / MANIFEST_FILE
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no manifest (write bundles with write_bundle)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    need = ("schema", "table_id", "title", "experiment", "command", "commit", "device", "date",
            "preset", "budget", "claims", "files", "references_only")
    missing = [k for k in need if k not in doc]
    if missing:
        raise ValueError(f"{path}: missing keys {missing}")
    if doc["schema"] != SCHEMA:
        raise ValueError(f"{path}: schema {doc['schema']}, this code reads {SCHEMA}")
    if doc["table_id"] != Path(bundle_dir).name:
        raise ValueError(f"{path}: table_id {doc['table_id']!r} is not its folder's name")
    return doc


def recompute_decisions(bundle_dir: str | os.PathLike) -> list[stats.Decision]:
    """The manifest's decisions again, from per_seed.json's outcomes and bootstrap key."""
    bundle_dir = Path(bundle_dir)
    manifest = read_manifest(bundle_dir)
    doc = json.loads((bundle_dir / PER_SEED_FILE).read_text(encoding="utf-8"))
    if "outcomes" not in doc:
        raise ValueError(f"{bundle_dir}: {doc.get('outcomes_omitted', 'no outcomes stored')}")
    boot = doc["bootstrap"]
    key = jax.random.wrap_key_data(np.asarray(boot["key_data"], np.uint32))
    out = []
    for c in manifest["claims"]:
        dtype = np.int64 if _statistic(c["metric"]) == "entropy" else np.float64
        a, b = (np.asarray(doc["outcomes"][m][c["metric"]], dtype)
                for m in (c["method_a"], c["method_b"]))
        out.append(stats.decide(
            a, b, kind=c["kind"], margin=c["margin"], key=_claim_key(key, c["claim_id"]),
            n_boot=boot["n_boot"], confidence=boot["confidence"],
            shared_starts=boot["shared_starts"], statistic=_statistic(c["metric"])))
    return out
