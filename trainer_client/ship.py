"""Make a training run the shipped policy: ``python -m trainer_client.ship RUN_DIR``.

Copies the run's ``policy.pt`` (or, with ``--policy-file best_policy.pt``, the
snapshot ``trainer_client.select`` chose) to ``trainer_client/policies/shipped.pt`` (what
``--policy shipped`` loads), its logs to ``policies/shipped_run/`` (the training
curves of the report), and records how it was made in ``policies/shipped.json``.
``make policy`` trains and ships in one command.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import time
from pathlib import Path

from trainer_client import checkpoint
from trainer_client.policy import SHIPPED_POLICY

RUN_FILES = (
    "episodes.csv",
    "train.csv",
    "config.json",
    "summary.json",
    "events.jsonl",
    "selection.json",
)


def ship(
    run: Path,
    command: str,
    target: Path = SHIPPED_POLICY.parent,
    note: str | None = None,
    policy_file: str = "policy.pt",
) -> Path:
    """Copy the run's policy and logs into ``target``; returns the record's path."""
    policy = checkpoint.load(run / policy_file, weights_only=True)
    (target / "shipped_run").mkdir(parents=True, exist_ok=True)
    shipped = target / SHIPPED_POLICY.name
    shutil.copyfile(run / policy_file, shipped)
    for name in RUN_FILES:
        if (run / name).exists():
            shutil.copyfile(run / name, target / "shipped_run" / name)
    record = {
        "command": command,
        "policy_file": policy_file,
        "trained": policy["trained"],
        "shipped": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "machine": f"{platform.machine()}, {platform.system()}, Python {platform.python_version()}",
        "size_bytes": shipped.stat().st_size,
    }
    if note:
        record["note"] = note
    record_path = target / "shipped.json"
    record_path.write_text(json.dumps(record, indent=2) + "\n")
    return record_path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("run", type=Path, help="a chaser train run directory")
    parser.add_argument("--command", required=True, help="the command that trained it")
    parser.add_argument("--note", help="anything else a reader needs to reproduce it")
    parser.add_argument("--policy-file", default="policy.pt", help="which file of the run")
    args = parser.parse_args()
    record = ship(args.run, args.command, note=args.note, policy_file=args.policy_file)
    print(record.read_text())


if __name__ == "__main__":
    main()
