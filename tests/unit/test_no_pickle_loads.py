"""No code path unpickles anything a user can hand us (results folders, checkpoints, scenario files)."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SOURCES = [p for d in ("taichi_cov", "controllers", "geometry", "benchmarks") for p in (ROOT / d).rglob("*.py")]
UNSAFE = [re.compile(r"\bpickle\.loads?\("), re.compile(r"\b(dill|joblib|shelve|marshal)\.load"),
          re.compile(r"allow_pickle\s*=\s*True"), re.compile(r"\bnp\.load\((?!.*allow_pickle=False)")]


def test_no_source_file_unpickles_or_loads_numpy_files_with_pickle():
    assert SOURCES
    hits = [f"{p.relative_to(ROOT)}:{k}: {line.strip()}" for p in SOURCES
            for k, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
            if any(rx.search(line) for rx in UNSAFE)]
    assert hits == []
