"""The ``aliked`` model family (the shipped model's): ALIKED's network (``net``), its deformable
convolution in plain torch (``deform``), the model with its inference rule (``model``,
``HybridAliked``) and the ONNX export (``export``)."""
