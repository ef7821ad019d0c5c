"""The front door: the graphs that `make train / evaluate / deploy` run, as processes.

    tables    the one table: nodes, parameter files, arguments, and each graph's plan
    graph     starting, watching and stopping node processes (`ros2 run`, launch's respawn)
    cli       the command lines built from the table; one-line errors; the closing exit line
    train     `ros2 run snn_mh_launch train`: one training (make train)
    evaluate  `ros2 run snn_mh_launch evaluate`: a trained network on the test seeds (make evaluate)
    deploy    `ros2 run snn_mh_launch deploy`: a trained controller driving a robot (make deploy)

The launch files (share/snn_mh_launch/launch/) start the same graphs from the same table.
"""
