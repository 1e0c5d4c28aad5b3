"""A benchmark mode's run rewrites its own RESULTS.md part and keeps the other mode's."""

from __future__ import annotations

from athena_ros.bench.sections import update_mode_sections


def test_a_quick_run_keeps_the_full_part_whose_json_is_elsewhere(tmp_path):
    results = tmp_path / "RESULTS.md"
    results.write_text("# Results\n\n## Bench\n\n### Full mode\n\nold full figures\n\n"
                       "### Quick mode (`--quick`)\n\nold quick figures\n\n## Next\n\nkept\n")
    defaults = {"full": str(tmp_path / "full.json"), "quick": str(tmp_path / "quick.json")}
    update_mode_sections(results, "Bench", defaults["quick"], defaults,
                         lambda p: f"new quick {p['x']}", {"x": 7})
    text = results.read_text()
    assert "old full figures" in text  # full.json is not in this work tree: part kept
    assert "new quick 7" in text and "old quick figures" not in text
    assert text.index("### Full mode") < text.index("### Quick mode") < text.index("## Next")
    assert "kept" in text
