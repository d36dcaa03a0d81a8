"""The README's generated tables equal what the results files give (eval.readme), and the check notices a change."""

import shutil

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


def test_the_mesh_sentence_follows_table4(tmp_path):
    """The mesh-convergence block is the text of results/table4.md's mesh section, not typed into the README."""
    results = tmp_path / "results"
    shutil.copytree(RESULTS, results)
    path = results / "table4.md"
    text = README.read_text()
    path.write_text(path.read_text().replace("Result: ", "Result (changed): ", 1))
    assert "mesh" in stale_blocks(text, results)
    assert "Result (changed): " in render(text, results)
