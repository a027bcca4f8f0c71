"""A campaign's folder, resumable: results.jsonl (one JSON line per finished run, appended
and flushed as each ends) and campaign.json (what the runs depend on, checked on resume)."""

from __future__ import annotations

import json
from pathlib import Path

from testbed.campaigns.campaign import CAMPAIGN, RESULTS, Campaign, CampaignError


def read_results(path: Path) -> list[dict]:
    """The runs in a results.jsonl; a torn last line (killed while writing) is dropped."""
    if not path.exists():
        return []
    out = []
    lines = path.read_text(encoding="utf-8").splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break
            raise CampaignError(f"{path}: line {i + 1} is not JSON; fix or remove it") from None
        if not isinstance(r, dict) or not isinstance(r.get("seed"), int):
            raise CampaignError(f"{path}: line {i + 1} is not a run result (no integer 'seed')")
        out.append(r)
    return out


def drop_torn_tail(path: Path) -> None:
    """Cut a partial last line so the next append starts on a line of its own."""
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        path.write_bytes(data[: data.rfind(b"\n") + 1])


def prepare(campaign: Campaign, out: Path, resume: bool) -> list[dict]:
    """The output folder ready to append to; the runs already in it (resume)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CampaignError(f"--out {out}: cannot create the folder: {e.strerror}") from None
    results, meta = out / RESULTS, out / CAMPAIGN
    have = results.exists() and results.stat().st_size > 0
    if have and not resume:
        raise CampaignError(f"{results} already holds runs: pass --resume to continue that campaign, "
                            "or choose another --out")
    if resume and meta.exists():
        try:
            old = json.loads(meta.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            raise CampaignError(f"{meta}: not JSON; it records what the runs depend on") from None
        diff = [f"{k} {old.get(k)!r} (now {v!r})" for k, v in campaign.identity().items() if old.get(k) != v]
        if diff:
            raise CampaignError(f"--resume: {out} holds a campaign with other settings: " + ", ".join(diff))
    elif have:
        raise CampaignError(f"--resume: {meta} is missing, cannot tell what {results} was run with")
    meta.write_text(json.dumps(campaign.identity(), indent=2) + "\n", encoding="utf-8")
    if not have:
        return []
    drop_torn_tail(results)
    return read_results(results)

