"""The OriNet LSTM family (torch): the network (`model`), its variants (`variants`), the numpy windows
it trains on (`windows`) and the training loop with its dropout schedule (`train`). Nothing in
`training.filters` needs it at import time.
"""
