"""Neural-network building blocks shared by the models: kNN, Chamfer loss, serialization,
subsampling."""
