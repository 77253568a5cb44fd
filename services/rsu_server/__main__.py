from services.common import run_main
from services.rsu_server.service import main

run_main(main)
