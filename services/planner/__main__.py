"""`python -m services.planner`: run one planner service instance on the bus."""

import sys

from common.entry import service_main
from services.planner.service import SERVICE

if __name__ == "__main__":
    sys.exit(service_main(SERVICE))
