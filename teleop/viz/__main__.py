"""``python -m teleop.viz --serve ...``: the meshcat server process of the viewer."""

import sys

from teleop.viz import serve_main

raise SystemExit(serve_main(sys.argv[1:]))
