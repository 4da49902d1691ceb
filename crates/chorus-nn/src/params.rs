//! The parameter store: every tensor of a model in one contiguous buffer.

/// Handle to one named parameter tensor inside a [`Params`] store.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ParamId(pub usize);

/// Name, shape and location of one parameter tensor.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ParamInfo {
    /// Unique dotted name, e.g. `agent0.gru.weight_ih` (the safetensors key).
    pub name: String,
    /// Row-major shape (PyTorch's layout for the same tensor).
    pub shape: Vec<usize>,
    /// Start in [`Params::data`].
    pub offset: usize,
    /// Number of elements.
    pub len: usize,
}

/// All parameters of a model with their gradients, as two flat buffers of equal length.
#[derive(Clone, Debug, Default)]
pub struct Params {
    /// Values of every parameter, back to back.
    pub data: Vec<f32>,
    /// Gradients, laid out like `data`. Backward passes accumulate into it.
    pub grad: Vec<f32>,
    infos: Vec<ParamInfo>,
}

impl Params {
    /// An empty store.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a zero-initialised tensor. Panics if `name` is already taken: names are chosen by
    /// model code, never by user input, so a duplicate is a programming error.
    pub fn add(&mut self, name: &str, shape: &[usize]) -> ParamId {
        assert!(self.find(name).is_none(), "duplicate parameter name {name}");
        let len = shape.iter().product();
        let offset = self.data.len();
        self.data.resize(offset + len, 0.0);
        self.grad.resize(offset + len, 0.0);
        self.infos.push(ParamInfo {
            name: name.to_string(),
            shape: shape.to_vec(),
            offset,
            len,
        });
        ParamId(self.infos.len() - 1)
    }

    /// Total number of scalars.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// Whether the store holds no parameters.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Every tensor, in creation order.
    pub fn infos(&self) -> &[ParamInfo] {
        &self.infos
    }

    /// Metadata of one tensor.
    pub fn info(&self, id: ParamId) -> &ParamInfo {
        &self.infos[id.0]
    }

    /// The tensor called `name`.
    pub fn find(&self, name: &str) -> Option<ParamId> {
        self.infos.iter().position(|i| i.name == name).map(ParamId)
    }

    /// Values of one tensor.
    pub fn get(&self, id: ParamId) -> &[f32] {
        let i = &self.infos[id.0];
        &self.data[i.offset..i.offset + i.len]
    }

    /// Mutable values of one tensor.
    pub fn get_mut(&mut self, id: ParamId) -> &mut [f32] {
        let i = &self.infos[id.0];
        &mut self.data[i.offset..i.offset + i.len]
    }

    /// Gradient of one tensor.
    pub fn grad(&self, id: ParamId) -> &[f32] {
        let i = &self.infos[id.0];
        &self.grad[i.offset..i.offset + i.len]
    }

    /// Mutable gradient of one tensor.
    pub fn grad_mut(&mut self, id: ParamId) -> &mut [f32] {
        let i = &self.infos[id.0];
        &mut self.grad[i.offset..i.offset + i.len]
    }

    /// Values and gradient of one tensor at once (for layers' backward passes).
    pub fn get_with_grad(&mut self, id: ParamId) -> (&[f32], &mut [f32]) {
        let i = &self.infos[id.0];
        let r = i.offset..i.offset + i.len;
        (&self.data[r.clone()], &mut self.grad[r])
    }

    /// The contiguous range `[start, end)` of [`Params::data`] covered by tensors created
    /// between `first` and `last` inclusive: the slice an optimiser of one module steps.
    pub fn range(&self, first: ParamId, last: ParamId) -> std::ops::Range<usize> {
        let a = &self.infos[first.0];
        let b = &self.infos[last.0];
        a.offset..b.offset + b.len
    }

    /// Sets every gradient to zero.
    pub fn zero_grad(&mut self) {
        self.grad.fill(0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tensors_are_contiguous_and_named() {
        let mut p = Params::new();
        let w = p.add("l.weight", &[3, 2]);
        let b = p.add("l.bias", &[3]);
        assert_eq!(p.len(), 9);
        assert_eq!(p.info(b).offset, 6);
        p.get_mut(w)[5] = 2.0;
        assert_eq!(p.data[5], 2.0);
        assert_eq!(p.find("l.bias"), Some(b));
        assert_eq!(p.range(w, b), 0..9);
    }
}
