from services.common import run_main
from services.digital_twin.service import main

run_main(main)
