from coffee.eval.bench import main

main()
