from services.common import run_main
from services.vehicle_agent.service import main

run_main(main)
