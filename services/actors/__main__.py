"""`python -m services.actors`: run one actors service instance on the bus."""

import sys

from common.entry import service_main
from services.actors.service import SERVICE

if __name__ == "__main__":
    sys.exit(service_main(SERVICE))
