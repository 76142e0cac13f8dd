"""aatrack's tracker: reads built artifacts only (never imports aatrack_build)."""
