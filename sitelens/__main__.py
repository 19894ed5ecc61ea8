from sitelens.cli import run

run()
