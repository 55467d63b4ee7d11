"""The drive's results: ``results.json`` (schema in ``docs/formats.md``), ``report.md`` and two
figures — the continual-learning curve (running success rate and cumulative collisions against the episode
index, and success against the bank size, every configuration on the same seeds) and the mean latency of
each stage per configuration."""

from __future__ import annotations

from pathlib import Path

from workbench.fileio import write_json_atomic, write_text_atomic
from workbench.runner.rounds import summarize_rounds
from workbench.sim.presets import preset_record, sim_config

CONTROL = {"highway": "highway-env meta-action controller (sim.ego.EgoVehicle)",
           "pid": "PID controllers on the meta-action targets (runner.control.PIDControl)"}
STAGES = ("perceive", "embed", "embed_text", "retrieve", "prompt", "llm", "decide", "simulate", "overhead")


def summarize(records: list[dict], names: list[str]) -> dict:
    out = {}
    for name in names:
        eps = sorted((r for r in records if r["config"] == name), key=lambda r: r["index"])
        if not eps:
            continue
        n, steps = len(eps), sum(r["steps"] for r in eps)
        half = n // 2
        first, second = eps[:half], eps[half:]
        lat = {}
        for st in sorted({k for r in eps for k in r["latency_ms"]}):  # step-weighted mean over the episodes
            lat[st] = round(sum(r["latency_ms"].get(st, 0.0) * r["steps"] for r in eps) / max(steps, 1), 3)
        out[name] = {
            "episodes": n, "success_rate": round(sum(r["success"] for r in eps) / n, 4),
            "collisions": sum(r["collisions"] for r in eps), "off_road": sum(bool(r["off_road"]) for r in eps),
            "mean_steps": round(steps / n, 3), "mean_speed_mps": round(sum(r["mean_speed_mps"] for r in eps) / n, 3),
            "mean_distance_m": round(sum(r["distance_m"] for r in eps) / n, 2),
            "fallback_rate": round(sum(r["fallbacks"] for r in eps) / max(steps, 1), 4),
            "success_rate_first_half": round(sum(r["success"] for r in first) / len(first), 4) if first else None,
            "success_rate_second_half": round(sum(r["success"] for r in second) / len(second), 4),
            "appended_experiences": sum((r.get("reflection") or {}).get("appended", 0) for r in eps),
            "reflections": sum(bool((r.get("reflection") or {}).get("accident")) for r in eps),
            "reflection_llm_failures": _count(f for r in eps if (f := (r.get("reflection") or {}).get("llm_failure"))),
            "ends": _count(r["end"] for r in eps), "latency_ms": lat}
    return out


def _count(xs) -> dict:
    d: dict = {}
    for x in xs:
        d[x] = d.get(x, 0) + 1
    return d


def drive_k(requested: int | None, manifest: dict) -> dict:
    """The k the fast configurations retrieve (``fast_k0`` aside), where it came from and whether it is the k the
    bundle's LLM was trained on: a drive never changes k silently."""
    r = manifest["retrieval"]
    k = requested if requested is not None else int(r["k"])
    trained = r.get("trained_k")
    source = "drive config" if requested is not None else f"bundle ({r.get('k_source', 'requested')})"
    return {"k": k, "k_source": source, "trained_k": trained,
            "k_differs_from_training": None if trained is None else k != trained}


def _preset_note(r: dict) -> str:
    fixed = [c for c in r.get("scenario_configs", []) if c.get("preset")]
    return "".join(f" Scenario {c['name']}: {c['sim']['lanes']} lanes, {c['sim']['vehicles']} vehicles, density "
                   f"{c['sim']['density']}, success = {c['sim']['steps']} decisions without a collision."
                   for c in fixed)


def write_results(out: Path, cfg, records: list[dict], manifest: dict) -> dict:
    order = {n: i for i, n in enumerate(cfg.configs)}
    every = sorted((r for r in records if r["config"] in order),
                   key=lambda r: (order[r["config"]], r.get("round", 0), r["index"]))
    eps = [r for r in every if r.get("round", 0) == 0]  # the summary compares configurations on round 0
    results = {"configs": summarize(eps, list(cfg.configs)), "episodes": every,
               "rounds": summarize_rounds(every, list(cfg.configs), getattr(cfg, "rounds", 0)),
               "seeds": sorted({r["seed"] for r in eps}), "scenarios": list(cfg.scenarios), "steps_max": cfg.steps,
               "scenario_configs": [preset_record(sc, sim_config(sc, steps=cfg.steps)) for sc in cfg.scenarios],
               "perception": manifest.get("perception", "ground_truth_templates"),
               "control": CONTROL[cfg.control], "reflection": cfg.reflection,
               "bundle": str(cfg.bundle), "prompt_version": manifest["prompt"]["version"],
               "llm_backend": cfg.llm.backend, **drive_k(cfg.k, manifest)}
    figures = plot(out, results) if cfg.plots else {}
    results["figures"] = figures
    write_json_atomic(out / "results.json", results)
    write_text_atomic(out / "report.md", render_report(results))
    return results


def render_report(r: dict) -> str:
    lines = ["# Closed-loop drive", "",
             f"{len(r['seeds'])} seed(s) per configuration, the same for every one; scenarios {r['scenarios']}; at "
             f"most {r['steps_max']} decisions at 2 Hz. Perception: {r['perception']}. Control: {r['control']}. "
             f"Fast LLM: {r['llm_backend']}, k = {r['k']} ({r.get('k_source')}; trained at k = "
             f"{r.get('trained_k')}{', DIFFERENT' if r.get('k_differs_from_training') else ''}), "
             f"prompt {r['prompt_version']}. "
             f"Reflection (slow system): {r.get('reflection', 'analytic')}.{_preset_note(r)}", "",
             "| config | episodes | success | collisions | off-road | mean steps | mean speed (m/s) | fallback rate "
             "| success 1st / 2nd half | appended |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, c in r["configs"].items():
        halves = f"{c['success_rate_first_half']} / {c['success_rate_second_half']}"
        lines.append(f"| {name} | {c['episodes']} | {c['success_rate']:.3f} | {c['collisions']} | {c['off_road']} | "
                     f"{c['mean_steps']:.1f} | {c['mean_speed_mps']:.2f} | {c['fallback_rate']:.3f} | {halves} | "
                     f"{c['appended_experiences']} |")
    failed = {n: c["reflection_llm_failures"] for n, c in r["configs"].items() if c.get("reflection_llm_failures")}
    if failed:
        lines += ["", f"Reflection endpoint failures (fell back per reflection_llm.on_failure): {failed}"]
    lines += ["", "Success: the episode reached its step limit or the end of the road without a collision or leaving "
              "the road (a deadlock, standing still with nothing to wait for, is not a success; a stop behind a wreck "
              "across the route with no lane to go round by, end `blocked`, is).", "",
              "## Latency per stage (ms per step, mean)", "", "| config | " + " | ".join(STAGES) + " |",
              "|---|" + "---|" * len(STAGES)]
    for name, c in r["configs"].items():
        lines.append(f"| {name} | " + " | ".join(f"{c['latency_ms'].get(s, 0.0):.2f}" for s in STAGES) + " |")
    if r.get("rounds"):
        lines += ["", "## Reflection rounds", "",
                  "Each round re-drives the seeds that failed, with the memories reflection wrote on them; the last "
                  "round re-drives every seed.", "",
                  "| config | round | episodes | success (every seed, latest) | failed seeds | fixed | broken | "
                  "appended |", "|---|---|---|---|---|---|---|---|"]
        for e in r["rounds"]:
            lines.append(f"| {e['config']} | {e['round']} | {e['episodes']} | {e['success_rate']} | "
                         f"{e['failed_seeds']} | {e['fixed_seeds']} | {e['broken_seeds']} | {e['appended']} |")
    videos = [e for e in r["episodes"] if e.get("video")]
    if videos:
        lines += ["", "## Episode videos", "", "The BEV the agent saw, its decision, the retrieved memories' decisions "
                  "(R: written by reflection) and the reflection after a collision.", ""]
        lines += [f"- {e['config']} round {e.get('round', 0)} seed {e['seed']} ({'success' if e['success'] else e['end']}): "
                  f"[{e['video']}]({e['video']})" for e in videos]
    if r.get("figures"):
        lines += ["", "## Figures", ""] + [f"![{k}]({v})" for k, v in r["figures"].items()]
    return "\n".join(lines) + "\n"


def plot(out: Path, r: dict) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = {}
    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    for c, name in enumerate(r["configs"]):
        eps = [e for e in r["episodes"] if e["config"] == name and e.get("round", 0) == 0]
        x = [e["index"] for e in eps]
        succ = [sum(e["success"] for e in eps[:i + 1]) / (i + 1) for i in range(len(eps))]
        coll = [sum(e["collisions"] for e in eps[:i + 1]) for i in range(len(eps))]
        style = {"marker": ".", "label": name, "color": f"C{c}"}  # one colour per configuration in every panel
        ax[0].plot(x, succ, **style)
        ax[1].plot(x, coll, **style)
        if any(e["bank_size"] for e in eps):
            ax[2].plot([e["bank_size"] for e in eps], succ, **style)
    ax[0].set(xlabel="episode index (same seeds for every config)", ylabel="running success rate", ylim=(-0.05, 1.05))
    ax[1].set(xlabel="episode index", ylabel="cumulative collisions")
    ax[2].set(xlabel="memory size at episode start (records)", ylabel="running success rate", ylim=(-0.05, 1.05))
    for a in ax:
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=8)
    fig.suptitle("Continual learning: reflection on vs off against the baselines")
    fig.tight_layout()
    fig.savefig(out / "continual_learning.png", dpi=110)
    plt.close(fig)
    figs["continual_learning"] = "continual_learning.png"
    fig, ax = plt.subplots(figsize=(8, 4))
    names = list(r["configs"])
    bottom = [0.0] * len(names)
    for st in STAGES:
        vals = [r["configs"][n]["latency_ms"].get(st, 0.0) for n in names]
        ax.bar(names, vals, bottom=bottom, label=st)
        bottom = [b + v for b, v in zip(bottom, vals, strict=True)]
    ax.set(ylabel="ms per step (mean)", title="Latency per stage")
    ax.legend(fontsize=8)
    plt.setp(ax.get_xticklabels(), rotation=20, ha="right")
    fig.tight_layout()
    fig.savefig(out / "latency.png", dpi=110)
    plt.close(fig)
    figs["latency"] = "latency.png"
    return figs
