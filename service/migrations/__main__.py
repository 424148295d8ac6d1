"""``python -m service.migrations revision "what changed"``: autogenerate the next revision."""

import sys

from service.migrations import revision

if len(sys.argv) != 3 or sys.argv[1] != "revision":
    sys.exit('usage: python -m service.migrations revision "what changed"')
print(revision(sys.argv[2]))
