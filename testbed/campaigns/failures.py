"""A Monte Carlo campaign's failed runs kept to repeat: each as failures/<name>.toml (its
scenario) and <name>.cmd (the `testbed sim` command), and failures/README listing them."""

from __future__ import annotations

import shlex
from pathlib import Path

import tomli_w

from testbed.campaigns.acceptance import failure_reasons
from testbed.campaigns.campaign import DEFAULT_MAX_TIME, FAILURES, Campaign


def reproduce_command(campaign: Campaign, seed: int, scenario_file: Path) -> str:
    """The `testbed sim` command line that repeats run `seed` from its saved scenario."""
    args = ["testbed", "sim", "--scenario", str(scenario_file), "--seed", str(seed),
            "--model-error", f"{campaign.model_error:g}"]
    if campaign.mode == "truth":
        args.append("--truth")
    if campaign.max_time != DEFAULT_MAX_TIME:
        args += ["--max-time", f"{campaign.max_time:g}"]
    if campaign.config:
        args += ["--config", campaign.config]
    return shlex.join(args)


def file_stem(scenario_name: str) -> str:
    return scenario_name.replace(":", "-").replace("/", "_")


def write_failures(results: list[dict], campaign: Campaign, out: Path) -> dict[int, dict]:
    """Each failed run as out/failures/<name>.toml + <name>.cmd, and a README listing them.

    Returns, per seed, {"file", "command"} for the summary. A run that could not draw its
    scenario has no file; its command uses random:SEED.
    """
    failed = [r for r in results if failure_reasons(r)]
    folder = out / FAILURES
    if not failed:
        return {}
    folder.mkdir(exist_ok=True)
    saved: dict[int, dict] = {}
    lines = ["# Failed runs of this campaign; each command repeats its run.", ""]
    for r in failed:
        why = "; ".join(failure_reasons(r))
        doc = r.get("scenario_doc")
        if doc:
            path = folder / f"{file_stem(doc['name'])}.toml"
            cmd = reproduce_command(campaign, r["seed"], path)
            header = (f"# testbed montecarlo ({campaign.mode}) failure: {why}\n"
                      f"# case {r.get('kind')}; reproduce with:\n# {cmd}\n")
            path.write_text(header + tomli_w.dumps(doc), encoding="utf-8")
            path.with_suffix(".cmd").write_text(cmd + "\n", encoding="utf-8")
            saved[r["seed"]] = {"file": str(path), "command": cmd}
        else:
            cmd = reproduce_command(campaign, r["seed"], Path(f"random:{r['seed']}"))
            saved[r["seed"]] = {"file": None, "command": cmd}
        lines += [f"## {r.get('scenario')} (seed {r['seed']}): {why}", cmd, ""]
    (folder / "README").write_text("\n".join(lines), encoding="utf-8")
    return saved
