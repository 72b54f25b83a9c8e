"""TDCNet in JAX/Flax: transparent-object depth completion.

The folder tree is the layer diagram (``lint-imports`` keeps it; a package imports only from
the packages below it):

    commands/     every main(): train, evaluate, predict, convert, prepare, export
    configs/      the experiment configs (get_config) and their validation
    training/     the host loop (trainer), the jitted steps, schedules, warm starts
    evaluation/   scoring, the Evaluator, results.json, pictures, report.html
    predict/      DepthCompleter for your frames, frame files, ROS bags, the compile cache
    export/       the ONNX graph of a checkpoint, the OpenVINO runtime
    checkpoints/  the checkpoint format, integrity checks, the training manager, conversion
    data/         TFDS builders, preprocessing, the input pipeline, the synthetic generator
    models/       the network: CNN and Swin branches, MFFM fusion, decoder
    objective/    the losses and their geometry
    inference.py  the one jitted forward
    runtime/      compiler options, host memory, sharding, progress, output checks
    batch.py      the batch contract (keys, shapes, dtypes)
    errors.py     UserError: what a command reports in one line
"""

__version__ = "0.1.0"
