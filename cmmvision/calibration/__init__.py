"""Camera-to-CMM calibration from images of a standard sphere."""
