from facecli.cli import main

main()
