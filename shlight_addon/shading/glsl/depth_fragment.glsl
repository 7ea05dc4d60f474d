/* The depth pre-pass: the receivers' vertex shader with an empty fragment. */
void main() { frag_color = vec4(0.0); }
