"""What a user sees: figures, the report page, the meshcat playback, overlaid comparisons."""
