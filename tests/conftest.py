"""Session-wide: the user cache (the Prefect database template) goes to a temporary directory, so
tests never read or write ~/.cache, and the session's first fresh Prefect home makes the template
that later fresh homes start from."""

import os
import tempfile

os.environ["COMBOU_CACHE_DIR"] = tempfile.mkdtemp(prefix="combou-cache-")
