"""The paper's model family (``hybridpoint``): the ResNet-18-based SuperPoint-style network
(``presets``, ``encoder``, ``heads``, ``net``), the model (``model``, ``HybridPoint``) and its
summary (``info``)."""
