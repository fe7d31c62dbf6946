"""Write the configuration reference and JSON Schemas from qcar_jax/schema.py.

    python experiments/config_reference.py          # docs/config_reference.md, docs/schema/*.schema.json
    python experiments/config_reference.py --check  # exit 1 if they are stale (tests/test_schema.py does this)
"""

import sys

from qcar_jax.schema import main

if __name__ == "__main__":
    sys.exit(main())
