"""`python -m services.classifier`: run one classifier service instance on the bus."""

import sys

from common.entry import service_main
from services.classifier.service import SERVICE

if __name__ == "__main__":
    sys.exit(service_main(SERVICE))
