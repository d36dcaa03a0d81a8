"""The README's generated tables equal what the results files give (eval.readme), and the check notices a change."""

import shutil

import pytest

from eval.readme import BLOCKS, README, RESULTS, render, stale_blocks


def test_readme_tables_match_the_results():
    assert stale_blocks(README.read_text()) == []


def test_a_changed_results_file_makes_its_block_stale(tmp_path):
    results = tmp_path / "results"
    shutil.copytree(RESULTS, results)
    text = README.read_text()
    assert stale_blocks(text, results) == []
    for name in BLOCKS:
        path = results / f"{name}.md"
        if not path.exists():
            continue
        table_row = next(line for line in path.read_text().splitlines() if line.startswith("| ") and "---" not in line)
        path.write_text(path.read_text().replace(table_row, table_row.replace("|", "| changed", 1), 1))
        assert name in stale_blocks(text, results)
        assert "| changed" in render(text, results)


@pytest.mark.parametrize("block, file, text", [("mesh", "table4.md", "Result: "),
                                               ("bench_env", "bench_env.txt", "UTurn-v0 "),
                                               ("bench_trig", "bench_trig.txt", "ES population")])
def test_a_block_of_text_follows_its_file(tmp_path, block, file, text):
    """The blocks that are not a table (the mesh-convergence sentences of results/table4.md, the env benchmark's
    report) are the files' text, not typed into the README."""
    results = tmp_path / "results"
    shutil.copytree(RESULTS, results)
    path = results / file
    readme = README.read_text()
    path.write_text(path.read_text().replace(text, f"(changed) {text}", 1))
    assert block in stale_blocks(readme, results)
    assert f"(changed) {text}" in render(readme, results)
