"""The GSDT network: backbones, graph construction, GNN layers, heads and the model that joins them."""
