"""DTXNET (Kawaharazuka et al., IROS 2019): the network, its training and its control rollout."""
