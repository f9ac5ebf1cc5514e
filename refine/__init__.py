"""Test-time refinement and the `refine` command (issues "Test-time refinement" and "The refine command"):
not built yet."""
