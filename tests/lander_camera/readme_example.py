"""The README's HIL client example, extracted from README.md (never copied into a test) and
run as written against a live server; only the endpoint is the caller's."""

from __future__ import annotations

from pathlib import Path

README = Path(__file__).resolve().parents[2] / "README.md"
ENDPOINT = "tcp://127.0.0.1:5570"  # the one the README's example connects to (hil.toml's)


def hil_example_block() -> str:
    """The first python block of the README's "Hardware in the loop" section."""
    text = README.read_text()
    block = text[text.index("### Hardware in the loop") :]
    block = block[block.index("```python\n") + len("```python\n") :]
    block = block[: block.index("```")]
    if f'HilClient("{ENDPOINT}")' not in block:
        raise AssertionError(f"the README's HIL example no longer connects to {ENDPOINT}")
    return block


def run_hil_example(endpoint: str) -> dict:
    """The example's namespace after running it against ``endpoint`` (its client closed)."""
    ns: dict = {}
    code = hil_example_block().replace(ENDPOINT, endpoint)
    exec(compile(code, str(README), "exec"), ns)
    ns["cli"].close()
    return ns
