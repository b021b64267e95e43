from bigrasp.cli import main

main()
