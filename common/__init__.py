"""Small shared helpers: bus, codec, rate loop, config. No process logic."""
