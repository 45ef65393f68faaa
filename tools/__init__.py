"""Developer tools that run from a checkout and are not installed with the plugin (the soak harness)."""
