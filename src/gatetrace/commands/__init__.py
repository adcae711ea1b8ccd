"""Command groups of the ``gatetrace`` CLI, one module per stage (thin wrappers only)."""
