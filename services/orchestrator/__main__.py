from services.common import run_main
from services.orchestrator.service import main

run_main(main)
