from gscd.cli import app

app(prog_name="gscd")
