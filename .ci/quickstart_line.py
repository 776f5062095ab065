"""Print command line N (1-based) of the first fenced block under README's '## Quick start'."""

import sys
from pathlib import Path

n = int(sys.argv[1])
text = Path(__file__).resolve().parent.parent.joinpath("README.md").read_text().splitlines()
start = next(i for i, line in enumerate(text) if line.strip().lower() == "## quick start")
fence = next(i for i in range(start, len(text)) if text[i].startswith("```"))
end = next(i for i in range(fence + 1, len(text)) if text[i].startswith("```"))
lines = [line for line in text[fence + 1 : end] if line.strip()]
if len(lines) != 2:
    sys.exit(f"README Quick start must hold exactly two command lines, found {len(lines)}")
print(lines[n - 1])
