"""What happens to a request before the network: body and header limits, middleware, image decoding, calibration checks, memory budget."""
