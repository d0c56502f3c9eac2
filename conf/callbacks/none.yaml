# No callbacks at all (no checkpoints either): for throw-away runs.
{}
