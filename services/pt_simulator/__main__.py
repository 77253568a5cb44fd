from services.common import run_main
from services.pt_simulator.service import main

run_main(main)
