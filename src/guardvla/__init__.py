"""GuardVLA: ownership verification for Vision-Language-Action policies (docs/architecture.md: the layers).

Every entry point (the CLI, the benchmark scripts, a user's import) is offline: set here, before any hub library
is imported (transformers imports bitsandbytes when installed, which would fetch a CPU kernel from the hub)."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
