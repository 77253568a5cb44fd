from services.common import run_main
from services.router.service import main

run_main(main)
