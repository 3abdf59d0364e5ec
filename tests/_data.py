"""Where the real public data lives: ``../shared/data`` beside the repository.

``OPTICNAV_SHARED_DATA`` overrides it. Tests that need it skip with a reason when absent.
"""

import os
from pathlib import Path

SHARED_DATA = Path(os.environ.get("OPTICNAV_SHARED_DATA",
                                  Path(__file__).resolve().parents[2] / "shared" / "data"))
