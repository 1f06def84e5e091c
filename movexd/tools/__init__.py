"""Developer and user tools shipped as console scripts."""
