"""`python -m services.learner`: run one learner service instance on the bus."""

import sys

from common.entry import service_main
from services.learner.service import SERVICE

if __name__ == "__main__":
    sys.exit(service_main(SERVICE))
