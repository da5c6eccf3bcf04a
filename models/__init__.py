"""The committed weights, each with its model card, installed as the ``keyservo_models`` data package.

Read them through :mod:`common.model_paths` (``--model`` path, then ``$KEYSERVO_MODELS``, then this package).
"""
