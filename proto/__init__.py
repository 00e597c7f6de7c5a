"""Protocol buffers of the networked federation (generated code lives in ``fmlirl.proto.v1``)."""
