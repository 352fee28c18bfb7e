"""Tasks: geometry, friction and defaults of the systems the dynamics simulate."""
